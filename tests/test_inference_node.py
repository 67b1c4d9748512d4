"""The inference node: skips stale inputs, publishes plans with stamps, resets the PID on a source change."""

from __future__ import annotations

import numpy as np
import pytest

from bus.codec import decode, encode
from bus.core import CoreRunner
from nodes.inference import InferenceCore, block_max
from bus.messages import example
from units import NS as S


def _frame(h=720, w=1280):
    f, a = example("RGBD", height=h, width=w)
    f.update(fx=700.0, fy=700.0, cx=w / 2, cy=h / 2, color_order="bgr")
    a["rgb"][:] = 120
    a["depth"][:] = 5.0
    return f, a


def _feed(r, t, *, camera=True, route=True, whill=True, cam_gen=1, seq=None, h=720, w=1280):
    seq = t // S if seq is None else seq
    if camera:
        f, a = _frame(h, w)
        r.receive("camera", *encode("RGBD", f, a, seq=seq, stamp_ns=t - 30_000_000, source="cam", gen=cam_gen), t)
    if route:
        rf, _ = example("LocalRoute")
        rf.update(rp1=[0.0, 10.0], rp2=[2.0, 20.0])
        r.receive("route", *encode("LocalRoute", rf, seq=seq, stamp_ns=t - 1, source="loc", gen=1), t)
    if whill:
        r.receive("whill", *encode("WhillState", example("WhillState")[0], seq=seq, stamp_ns=t - 2, source="w",
                                   gen=1), t)


class CountingPredictor:
    """Wraps a real tiny predictor and counts resets."""

    def __init__(self):
        from deepipc.inference import Predictor

        self.inner = Predictor.untrained("tiny", backend="eager", seed=0)
        self.resets = 0
        self.calls = 0

    def __call__(self, obs):
        self.calls += 1
        return self.inner(obs)

    def reset(self):
        self.resets += 1
        self.inner.reset()


@pytest.fixture(scope="module")
def predictor():
    return CountingPredictor()


def test_skips_a_cycle_whose_inputs_are_stale(predictor):
    core = InferenceCore(predictor, model_name="untrained-tiny")
    r = CoreRunner(core, start_ns=0)
    _feed(r, S, route=False)
    assert r.step(S) == []
    assert core.counters["skipped_stale"] == 1 and "route" in core.note
    calls = predictor.calls
    _feed(r, 2 * S)
    assert r.step(20 * S) == []  # everything went stale since
    assert predictor.calls == calls and core.counters["skipped_stale"] == 2


def test_publishes_a_plan_with_input_stamps_and_images(predictor):
    core = InferenceCore(predictor, model_name="untrained-tiny")
    r = CoreRunner(core, start_ns=0)
    _feed(r, S)
    out = r.step(S + 1000)
    assert len(out) == 1
    m = decode(out[0].payload, out[0].attachment, expect=("Prediction", 1))
    assert m.valid and m["camera_stamp_ns"] == S - 30_000_000 and m["route_stamp_ns"] == S - 1
    assert np.asarray(m["waypoints"]).shape == (3, 2) and m["compute_ms"] > 0
    assert m["seg"].dtype == np.uint8 and m["seg"].shape[0] <= 128 and m["bev"].shape[1] <= 256
    assert -1 <= m["steering"] <= 1 and 0 <= m["throttle"] <= 1
    # the same frame again: nothing new to plan from
    assert r.step(S + 2000) == [] and core.counters["skipped_no_new_frame"] == 1


def test_a_new_camera_generation_resets_the_pid(predictor):
    core = InferenceCore(predictor, model_name="untrained-tiny")
    r = CoreRunner(core, start_ns=0)
    _feed(r, S, cam_gen=1)
    r.step(S)
    before = predictor.resets
    _feed(r, S + S // 4, cam_gen=2, seq=0)
    assert predictor.resets == before + 1 and core.counters["pid_resets"] == 1
    assert len(r.step(S + S // 4)) == 1  # seq 0 of a new generation is a new frame


def test_an_observation_the_model_cannot_take_is_skipped_with_the_reason(predictor):
    core = InferenceCore(predictor, model_name="untrained-tiny")
    r = CoreRunner(core, start_ns=0)
    _feed(r, S, h=100, w=100)  # too small for the model's crop
    assert r.step(S) == []
    assert core.counters["skipped_bad_input"] == 1 and "bad observation" in core.note


def test_block_max_keeps_sparse_points():
    bev = np.zeros((256, 512), np.uint8)
    bev[255, 300] = 14
    small = block_max(bev)
    assert small.shape == (128, 256) and small.max() == 14


def test_plans_at_4_hz_on_average_each_on_a_fresh_frame(predictor):
    core = InferenceCore(predictor, model_name="untrained-tiny")
    r = CoreRunner(core, start_ns=0)
    plans, frames = [], []
    ms = 1_000_000
    for t in range(S, 5 * S + 1, 50 * ms):  # 50 ms steps: whill at 20 Hz, camera and route at 10 Hz
        r.receive("whill", *encode("WhillState", example("WhillState")[0], seq=t, stamp_ns=t, source="w", gen=1), t)
        woke = False
        if (t // ms) % 100 == 0:
            _feed(r, t, whill=False, seq=t // (100 * ms))
            frames.append(t)
            woke = True
        tick = (t // ms) % 250 == 0
        if woke or tick:
            if r.step(t):
                plans.append(t)
    gaps = np.diff(plans) / ms
    assert 15 <= len(plans) <= 17  # ~4 Hz over 4 s
    assert set(plans) <= set(frames)  # every plan was made as a frame arrived
    assert set(np.round(gaps).astype(int)) <= {200, 300}  # 200/300 ms apart: 4 Hz on average


def test_frames_that_came_during_a_plan_make_one_plan_on_the_newest(predictor):
    """The frames that arrived while a slow plan ran (the shell hands them over together) make one plan, from the
    newest of them, at once; nothing is left queued for a later plan."""
    core = InferenceCore(predictor, model_name="untrained-tiny")
    r = CoreRunner(core, start_ns=0)
    ms = 1_000_000
    _feed(r, S, seq=1)
    assert len(r.step(S)) == 1
    calls = predictor.calls
    for k in range(3):  # 10 Hz frames during a 300 ms plan
        _feed(r, S + (k + 1) * 100 * ms, seq=2 + k)
    out = r.step(S + 300 * ms + 1)
    assert len(out) == 1 and predictor.calls == calls + 1
    assert decode(out[0].payload, out[0].attachment)["camera_stamp_ns"] == S + 300 * ms - 30_000_000
    assert r.step(S + 300 * ms + 2) == [] and predictor.calls == calls + 1


def test_a_tick_never_plans_on_a_frame_that_has_waited(predictor):
    """A frame that came too early for the next plan is not planned on later by the tick: the plan waits for the
    next frame and starts as it arrives."""
    core = InferenceCore(predictor, model_name="untrained-tiny")
    r = CoreRunner(core, start_ns=0)
    ms = 1_000_000
    _feed(r, S, seq=1)
    assert len(r.step(S)) == 1  # the next plan is due at S + 250 ms
    _feed(r, S + 190 * ms, seq=2)  # 60 ms before it is due: too early
    assert r.step(S + 190 * ms) == []
    r.receive("whill", *encode("WhillState", example("WhillState")[0], seq=9, stamp_ns=S, source="w", gen=1),
              S + 240 * ms)
    assert r.step(S + 250 * ms) == []  # the tick: the frame of S + 190 ms has waited 60 ms, no plan on it
    _feed(r, S + 290 * ms, seq=3)
    out = r.step(S + 290 * ms)
    assert len(out) == 1
    assert decode(out[0].payload, out[0].attachment)["camera_stamp_ns"] == S + 290 * ms - 30_000_000


def test_precision_flag_defaults_to_auto_and_bf16_needs_openvino():
    import argparse

    from nodes.inference import add_args, build_predictor

    p = argparse.ArgumentParser()
    add_args(p)
    args = p.parse_args(["--untrained", "tiny", "--backend", "eager"])
    assert args.precision == "auto"  # the eager backend's auto is its only precision, fp32
    predictor, name = build_predictor(args)
    assert name == "untrained-tiny" and predictor.backend.precision == "fp32"
    with pytest.raises(ValueError, match="onnxruntime backend runs fp32 only"):
        build_predictor(p.parse_args(["--untrained", "tiny", "--backend", "onnxruntime", "--precision", "bf16"]))
    with pytest.raises(SystemExit):
        p.parse_args(["--precision", "fp16"])
