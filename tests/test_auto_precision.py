"""``--precision auto``: the CPU's capabilities read in one place, the choice as a pure function of what was
measured, its cached verdict (key, hit, miss, a corrupt file), and a tiny checkpoint through OpenVINO end to end."""

from __future__ import annotations

import json
import logging

import pytest
import torch

from deepipc import cpu as cpu_mod
from deepipc import precision
from deepipc.checkpoint import TrainingMetadata, save_checkpoint
from deepipc.config import TINY
from deepipc.cpu import CpuInfo, detect, parse_cpuinfo
from deepipc.inference import Predictor
from deepipc.model import DeepIPC
from deepipc.precision import Measured, Rule, Verdict, choose, load_verdict, save_verdict, verdict_key

pytestmark = pytest.mark.usefixtures("single_torch_thread")

AMD_ZEN3 = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 7B13 64-Core Processor
flags\t\t: fpu sse sse2 ssse3 sse4_1 sse4_2 avx f16c fma avx2 bmi2 sha_ni vaes

processor\t: 1
model name\t: AMD EPYC 7B13 64-Core Processor
flags\t\t: fpu sse avx2
"""
XEON_AMX = """processor\t: 0
model name\t: Intel(R) Xeon(R) Processor
flags\t\t: fpu avx fma avx2 avx512f avx512bw avx_vnni avx512_bf16 avx512_vnni amx_bf16 amx_tile amx_int8
"""
AVX2_ONLY = CpuInfo("AMD EPYC 7B13 64-Core Processor", ("avx2", "fma"), True, ("FP32", "INT8", "BIN"))
AMX = CpuInfo("Intel(R) Xeon(R) Processor", ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16",
                                             "amx_bf16", "amx_int8"), True, ("BF16", "FP32", "INT8", "BIN"))


# --- the CPU ----------------------------------------------------------------------------------------------------------


def test_cpuinfo_gives_the_model_and_the_flags_that_matter(tmp_path):
    assert parse_cpuinfo(AMD_ZEN3) == ("AMD EPYC 7B13 64-Core Processor", ("avx2", "fma"))
    model, flags = parse_cpuinfo(XEON_AMX)
    assert model == "Intel(R) Xeon(R) Processor"
    assert flags == ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8")
    f = tmp_path / "cpuinfo"
    f.write_text(AMD_ZEN3)
    amd = detect(None, f)
    assert amd.flags_known and not amd.native_bf16 and amd.native_int8  # by the flags alone, without OpenVINO
    assert amd.native_precisions() == ("fp32", "int8") and "not installed" in amd.describe()
    missing = detect(("FP32",), tmp_path / "nowhere")
    assert not missing.flags_known and missing.flags == () and "unknown (no /proc/cpuinfo)" in missing.describe()
    with pytest.raises(ValueError, match="unknown CPU flag 'avx9'"):
        amd.has("avx9")


def test_openvino_has_the_last_word_on_what_is_native():
    # A virtual machine may show avx512_bf16 while OpenVINO, which runs the model, does not use it.
    shown = CpuInfo("vm", ("avx2", "avx512f", "avx512_bf16"), True, ("FP32", "INT8"))
    assert not shown.native_bf16 and shown.native_precisions() == ("fp32", "int8")
    assert AMX.native_precisions() == ("fp32", "bf16", "int8")
    assert AVX2_ONLY.native_precisions() == ("fp32", "int8")
    line = AMX.describe()
    assert line.startswith("CPU Intel(R) Xeon(R) Processor: flags avx2") and "amx_bf16" in line \
        and "native precisions fp32, bf16, int8" in line


def test_an_instruction_set_cap_is_what_the_cpu_can_do(tmp_path):
    """ONEDNN_MAX_CPU_ISA=AVX2 on an AMX Xeon: OpenVINO's kernels keep to AVX2 while its capabilities still list
    BF16, so the capped flags decide: an AVX-512 machine measures what an AVX2-only one runs."""
    f = tmp_path / "cpuinfo"
    f.write_text(XEON_AMX)
    full = detect(("BF16", "FP32", "INT8"), f, environ={})
    capped = detect(("BF16", "FP32", "INT8"), f, environ={"ONEDNN_MAX_CPU_ISA": "avx2"})
    assert full.isa_cap is None and full.native_precisions() == ("fp32", "bf16", "int8")
    assert capped.isa_cap == "AVX2" and capped.flags == ("avx2", "fma") and capped.openvino == ("FP32", "INT8")
    assert capped.native_precisions() == ("fp32", "int8") and "(capped at AVX2)" in capped.describe()
    assert capped.key() != full.key() and capped.to_dict()["isa_cap"] == "AVX2"
    bf16 = detect(("BF16", "FP32", "INT8"), f, environ={"DNNL_MAX_CPU_ISA": "AVX512_CORE_BF16"})
    assert bf16.native_bf16 and not bf16.has("amx_bf16")
    assert detect(None, f, environ={"ONEDNN_MAX_CPU_ISA": "ALL"}).isa_cap is None  # no cap at all
    with pytest.raises(ValueError, match="ONEDNN_MAX_CPU_ISA='avx3' is not a oneDNN ISA name"):
        detect(None, f, environ={"ONEDNN_MAX_CPU_ISA": "avx3"})


# --- the choice ---------------------------------------------------------------------------------------------------


def _m(p, ms, wp=0.0, ctl=0.0, mean=0.0):
    return Measured(p, ms, wp, ctl, mean, 0.0)


def test_the_fastest_native_precision_within_the_rule_wins():
    fp32, bf16, int8 = _m("fp32", 17.0), _m("bf16", 10.0, 0.015, 0.005, 0.002), _m("int8", 8.0, 0.004, 0.01, 0.004)
    assert choose([fp32, bf16], AMX.native_precisions())[0] == "bf16"
    assert choose([fp32, bf16, int8], AMX.native_precisions())[0] == "int8"
    p, why = choose([fp32, bf16, int8], AVX2_ONLY.native_precisions())
    assert p == "int8" and "bf16 not native on this CPU" in why
    # Faster but off fp32: refused, each bound by itself.
    for bad in (_m("bf16", 5.0, wp=0.021), _m("bf16", 5.0, ctl=0.03), _m("bf16", 5.0, mean=0.006)):
        p, why = choose([fp32, bad], AMX.native_precisions())
        assert p == "fp32" and "bf16 off fp32" in why and "fp32 is the fallback" in why
    # A bound exactly met passes.
    assert choose([fp32, _m("bf16", 5.0, 0.02, 0.02, 0.005)], AMX.native_precisions())[0] == "bf16"
    # Native and within the rule, but slower than fp32 (a CPU where the conversions cost more than they save).
    p, why = choose([fp32, _m("bf16", 19.0)], AMX.native_precisions())
    assert p == "fp32" and "fp32 is the fastest" in why


def test_fp32_is_the_fallback_when_nothing_else_is_native_or_timed():
    assert choose([_m("fp32", 40.0), _m("bf16", 10.0)], AVX2_ONLY.native_precisions())[0] == "fp32"
    assert choose([_m("fp32", 40.0)], ["fp32"]) == ("fp32", "no other precision qualifies; fp32 is the fallback "
                                                          "(fp32 40.0 ms)")
    assert choose([_m("bf16", 10.0)], AMX.native_precisions())[0] == "fp32"  # no reference: the reference
    assert choose([], AMX.native_precisions())[0] == "fp32"
    tight = Rule(waypoints_m=0.001)
    assert choose([_m("fp32", 17.0), _m("bf16", 10.0, wp=0.0015)], AMX.native_precisions(), tight)[0] == "fp32"


def test_measure_compares_every_candidate_with_fp32_frame_by_frame():
    import numpy as np

    from deepipc.runtime import RawOutputs

    class Fake:
        def __init__(self, wp_off, st_off):
            self.wp_off, self.st_off, self.calls = wp_off, st_off, 0

        def run_check(self, frame):
            self.calls += 1
            k = float(frame.rgb[0, 0, 0, 0])  # the frame's number
            seg = np.zeros((2, 2), np.uint8)
            seg[0, 0] = self.st_off > 0
            return RawOutputs(seg, np.full((3, 2), k + self.wp_off * k, np.float32), 0.1 + self.st_off * k, 0.5)

    frames = [precision.CheckFrame(np.full((1, 2, 2, 3), k, np.uint8), np.zeros((1, 2, 2), np.int32),
                                   np.zeros((1, 2, 2), np.float32), np.zeros((1, 2), np.float32)) for k in (1, 2, 4)]
    backends = {"fp32": Fake(0.0, 0.0), "bf16": Fake(0.001, 0.002)}
    fp32, bf16 = precision.measure(backends, frames, blocks=2)
    assert (fp32.precision, fp32.waypoints_m, fp32.controls, fp32.seg_pixel_fraction) == ("fp32", 0.0, 0.0, 0.0)
    assert bf16.waypoints_m == pytest.approx(0.004, rel=1e-3)  # the worst frame, not the mean
    assert bf16.controls == pytest.approx(0.008, rel=1e-3) and bf16.controls_mean == pytest.approx(0.014 / 3, rel=1e-3)
    assert bf16.seg_pixel_fraction == 0.25
    assert backends["bf16"].calls == 2 * (1 + len(frames)) and bf16.median_ms >= 0  # an untimed call per block
    with pytest.raises(ValueError, match="needs the fp32 backend"):
        precision.measure({"bf16": Fake(0, 0)}, frames)


def test_a_command_no_precision_has_is_no_deviation_and_one_only_fp32_has_is_infinite():
    import numpy as np

    from deepipc.runtime import RawOutputs

    class Waypoints:  # AIM-MT: waypoints only; ``lose`` drops the commands fp32 has (a broken candidate)
        def __init__(self, steering):
            self.steering = steering

        def run_check(self, frame):
            return RawOutputs(np.zeros((2, 2), np.uint8), np.zeros((4, 2), np.float32), self.steering, self.steering)

    frames = [precision.CheckFrame(np.zeros((1, 2, 2, 3), np.uint8), None, np.zeros((1, 2, 2), np.float32),
                                   np.zeros((1, 2), np.float32), np.zeros((1, 2, 2, 3), np.float32))]
    nan = float("nan")
    _, bf16 = precision.measure({"fp32": Waypoints(nan), "bf16": Waypoints(nan)}, frames, blocks=1)
    assert bf16.controls == bf16.controls_mean == 0.0
    _, lost = precision.measure({"fp32": Waypoints(0.1), "bf16": Waypoints(nan)}, frames, blocks=1)
    assert lost.controls == float("inf") and Rule().failures(lost)
    back = Verdict.from_json(_verdict("k").to_json().replace('"controls": 0.0', '"controls": Infinity', 1))
    assert float("inf") in [m.controls for m in back.measured]  # a cached verdict may hold it


# --- the cached verdict -----------------------------------------------------------------------------------------------


def _verdict(key, p="bf16"):
    return Verdict(p, "why", (_m("fp32", 17.0), _m(p, 10.0)), AMX.to_dict(), "8 synthetic frames",
                   {"waypoints_m": 0.02}, key, "2026.4.1", 0.0)


def test_the_verdict_key_changes_with_the_checkpoint_the_cpu_and_the_runtime():
    base = verdict_key("tiny-aaaa", AMX, "2026.4.1", None, None)
    assert base == verdict_key("tiny-aaaa", AMX, "2026.4.1", None, None)
    other_cpu = CpuInfo("Intel(R) Xeon(R) Platinum 8480+", AMX.flags, True, AMX.openvino)
    fewer_flags = CpuInfo(AMX.model, AMX.flags[:3], True, AMX.openvino)
    changed = [verdict_key("tiny-bbbb", AMX, "2026.4.1", None, None),
               verdict_key("tiny-aaaa", other_cpu, "2026.4.1", None, None),
               verdict_key("tiny-aaaa", fewer_flags, "2026.4.1", None, None),
               verdict_key("tiny-aaaa", AMX, "2026.5.0", None, None),
               verdict_key("tiny-aaaa", AMX, "2026.4.1", "calib-1", None),
               verdict_key("tiny-aaaa", AMX, "2026.4.1", None, 1),
               verdict_key("tiny-aaaa", AMX, "2026.4.1", None, None, Rule(waypoints_m=0.01))]
    assert base not in changed and len(set(changed)) == len(changed)


def test_a_saved_verdict_is_read_back_and_a_bad_one_is_ignored_with_a_warning(tmp_path, caplog):
    path = tmp_path / "precision" / "k.json"
    assert load_verdict(path, "k", AMX) is None  # none yet: quietly
    assert save_verdict(path, _verdict("k"))
    back = load_verdict(path, "k", AMX)
    assert back.cached and back.precision == "bf16" and back.measured[1] == _m("bf16", 10.0)
    assert list(path.parent.iterdir()) == [path]  # no temporary file left
    caplog.set_level(logging.WARNING, "deepipc.precision")
    cases = {"another key": (path.read_text(), "other"),
             "not native": (_verdict("k").to_json(), "k")}
    for name, (text, key) in cases.items():
        path.write_text(text)
        cpu = AVX2_ONLY if name == "not native" else AMX
        assert load_verdict(path, key, cpu) is None, name
    good = _verdict("k").to_json()
    for corrupt in (good[:len(good) // 2], "", "[]", good.replace('"bf16"', '"fp16"'),
                    good.replace("10.0", "NaN"), json.dumps({**json.loads(good), "format": "old"})):
        path.write_text(corrupt)
        assert load_verdict(path, "k", AMX) is None, corrupt[:40]
    assert caplog.text.count("is not usable") == 2 + 6 and "measuring again" in caplog.text


def test_a_verdict_write_that_fails_leaves_the_old_file_whole(tmp_path, monkeypatch):
    path = tmp_path / "k.json"
    assert save_verdict(path, _verdict("k", "fp32"))
    before = path.read_bytes()

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(precision.os, "replace", fail)
    assert not save_verdict(path, _verdict("k", "bf16"))
    assert path.read_bytes() == before and list(tmp_path.iterdir()) == [path]


# --- end to end, a tiny checkpoint through OpenVINO -------------------------------------------------------------------


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    pytest.importorskip("openvino")
    torch.manual_seed(5)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, DeepIPC(TINY), TrainingMetadata(epoch=1))
    return path


def _verdict_files(cache):
    return sorted(cache.glob("onnx/*/precision/*.json"))


def test_auto_measures_once_then_a_restart_reads_the_verdict(checkpoint, tmp_path, monkeypatch, caplog):
    from nodes.inference import add_args, build_predictor

    cache = tmp_path / "cache"
    first = Predictor.load(checkpoint, "openvino", precision="auto", cache_dir=cache, warmup_runs=0)
    v = first.backend.auto
    native = first.backend.cpu.native_precisions()
    assert not v.cached and v.frames == f"{precision.CHECK_FRAMES} synthetic frames"
    assert [m.precision for m in v.measured] == [p for p in native if p != "int8"]  # int8 only with calibration
    assert (v.precision, v.reason) == choose(v.measured, native)
    assert first.backend.precision == v.precision and v.cpu["model"] == first.backend.cpu.model
    ref = {m.precision: m for m in v.measured}["fp32"]
    assert ref.waypoints_m == ref.controls == 0.0 and ref.median_ms > 0
    [path] = _verdict_files(cache)
    assert json.loads(path.read_text())["precision"] == v.precision

    # The restart: the checkpoint's prepared entry (no torch) and the cached verdict (nothing measured again).
    def no_measuring(*a, **k):
        raise AssertionError("measured again")

    monkeypatch.setattr(precision, "measure", no_measuring)
    p = __import__("argparse").ArgumentParser()
    add_args(p)
    args = p.parse_args(["--checkpoint", str(checkpoint), "--backend", "openvino"])
    assert args.precision == "auto"
    monkeypatch.setenv("DEEPIPC_CACHE_DIR", str(cache))
    caplog.set_level(logging.INFO)
    again, _ = build_predictor(args)
    assert again.backend.auto.cached and again.backend.precision == v.precision
    lines = [r.getMessage() for r in caplog.records if r.name == "nodes.inference"]
    assert lines[0].startswith("inference: CPU ") and "native precisions" in lines[0]
    assert lines[1].startswith(f"inference: precision auto: {v.precision} (cached verdict, 8 synthetic frames)")

    # A corrupt verdict file: logged, measured again, rewritten whole.
    monkeypatch.undo()
    path.write_text('{"format": "deepipc-auto')
    caplog.clear()
    third = Predictor.load(checkpoint, "openvino", precision="auto", cache_dir=cache, warmup_runs=0)
    assert not third.backend.auto.cached and "is not usable" in caplog.text
    assert Verdict.from_json(path.read_text()).key == v.key and _verdict_files(cache) == [path]
    assert [p.name for p in path.parent.iterdir()] == [path.name]


def test_another_checkpoint_or_cpu_misses_the_verdict(checkpoint, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    Predictor.load(checkpoint, "openvino", precision="auto", cache_dir=cache, warmup_runs=0)
    other = tmp_path / "other.pt"
    torch.manual_seed(6)
    save_checkpoint(other, DeepIPC(TINY), TrainingMetadata(epoch=1))
    Predictor.load(other, "openvino", precision="auto", cache_dir=cache, warmup_runs=0)
    assert len(_verdict_files(cache)) == 2  # another export, another verdict

    real = cpu_mod.detect
    monkeypatch.setattr(cpu_mod, "detect", lambda caps=None, *a: CpuInfo(
        "AMD EPYC 7B13 64-Core Processor", ("avx2", "fma"), True, ("FP32", "INT8")))
    avx2 = Predictor.load(checkpoint, "openvino", precision="auto", cache_dir=cache, warmup_runs=0)
    assert not avx2.backend.auto.cached and len(_verdict_files(cache)) == 3
    # Without native bf16 and without calibration data, fp32 is all there is; bf16 asked for is refused.
    assert [m.precision for m in avx2.backend.auto.measured] == ["fp32"] and avx2.backend.precision == "fp32"
    with pytest.raises(ValueError, match=r"this CPU \(AMD EPYC 7B13 64-Core Processor\) has no native bf16"):
        Predictor.load(checkpoint, "openvino", precision="bf16", cache_dir=cache, warmup_runs=0)
    monkeypatch.setattr(cpu_mod, "detect", real)


def test_a_candidate_openvino_cannot_compile_is_left_out(checkpoint, tmp_path, monkeypatch, caplog):
    from deepipc import runtime

    real = runtime.OpenVinoBackend._compile

    def no_bf16(self, core, common, ov_precision):
        if ov_precision == "bf16":
            raise RuntimeError("Exception from src/plugins/intel_cpu: no bf16 today")
        return real(self, core, common, ov_precision)

    monkeypatch.setattr(runtime.OpenVinoBackend, "_compile", no_bf16)
    caplog.set_level(logging.WARNING, "deepipc.precision")
    auto = Predictor.load(checkpoint, "openvino", precision="auto", cache_dir=tmp_path, warmup_runs=0)
    assert auto.backend.precision == "fp32" and [m.precision for m in auto.backend.auto.measured] == ["fp32"]
    if auto.backend.cpu.native_bf16:
        assert "bf16 could not be compiled: Exception from src/plugins/intel_cpu" in auto.backend.auto.reason
        assert "it is no candidate" in caplog.text


def test_auto_on_a_backend_with_fp32_only_is_fp32(checkpoint, tmp_path, caplog):
    import argparse

    from nodes.inference import add_args, build_predictor

    p = argparse.ArgumentParser()
    add_args(p)
    caplog.set_level(logging.INFO, "nodes.inference")
    predictor, _ = build_predictor(p.parse_args(["--untrained", "tiny", "--backend", "eager"]))
    assert predictor.backend.precision == "fp32"
    assert "precision auto: fp32 (the eager backend runs nothing else)" in caplog.text
    assert Predictor.load(checkpoint, "onnxruntime", precision="auto", cache_dir=tmp_path,
                          warmup_runs=0).backend.precision == "fp32"
