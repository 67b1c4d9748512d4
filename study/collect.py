"""``deepipc collect``: the expert drives the simulated routes in lockstep and every run is recorded as MCAP.

The run is the live pipeline minus the model: the four mock devices, the localization node (it computes
``route.local``, the paper's two local route points, exactly as on the vehicle) and the expert on
``control.manual``. Every published message goes through the real codec and is written with the recorder's own
writer (``bus.mcap_io.RecordingWriter``), one channel per key, so a simulated recording is read by the dataset
exactly as a recording of a live run.

Two choices keep collection fast and the data set small (both are written into each file's ``deepipc.collect``
metadata record):

* the camera renders at the data set's 4 Hz (``--camera-hz``) instead of 10 Hz: a rendered frame costs ~25 ms;
* ``--store`` (default ``128x256``) records the camera frame already cropped to the model's centre 512x1024 region
  and nearest-subsampled by an integer stride, as a normal ``camera.rgbd`` message whose intrinsics are those of the
  subsampled grid (fx/s, cx - left)/s, ...), so back-projecting its depth gives the same points as back-projecting
  the full frame at the kept pixels; ``sim.labels`` is cropped alike. ``--store full`` records the 720x1280 frame
  exactly as a live run does (~5 MB per frame after zstd: hundreds of GB for the full protocol).
  ``128x256`` (the ``lite`` and, by a further /2, the ``tiny`` input) costs ~0.2 MB per frame; ``256x512``
  (the ``paper`` input) ~0.8 MB.

Protocol (paper Table 1): every train-val route once per condition (run seed 0) and every test route three times
per condition (run seeds 1, 2, 3). ``--split``, ``--routes``, ``--conditions`` and ``--runs`` select a part of it;
``--seeds`` drives other run seeds (other parked cars and people, other sensor noise): more days of the same
train-val routes, since one drive per route and condition shows the model only a handful of obstacles to go round.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from deepipc.config import CROP_HW  # the model's centre crop of the 720x1280 frame (all presets)
from bus.core import Core, Inputs, Out
from units import NS

log = logging.getLogger(__name__)
CONDITIONS = ("noon", "evening")
METADATA_NAME = "deepipc.collect"


def parse_store(text: str) -> tuple[int, int] | None:
    """'full' -> None, 'HxW' -> (H, W) (must divide the 512x1024 crop by one integer stride)."""
    if text == "full":
        return None
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--store expects 'full' or HxW (e.g. 128x256), got {text!r}") from None
    if CROP_HW[0] % h or CROP_HW[1] % w or CROP_HW[0] // h != CROP_HW[1] // w:
        raise argparse.ArgumentTypeError(f"--store {text}: must be 512x1024 divided by one integer stride "
                                         "(512x1024, 256x512, 128x256, 64x128)")
    return h, w


class CroppedCamera(Core):
    """Wraps a camera core: its ``camera.rgbd`` and ``sim.labels`` messages are cut to the model's centre crop
    and strided by ``stride`` before publishing; intrinsics follow the kept pixel grid."""

    def __init__(self, inner: Core, stride: int, rate_hz: float | None = None, crop_hw=CROP_HW):
        super().__init__()
        self.inner = inner
        self.name = inner.name
        self.inputs = dict(inner.inputs)
        self.outputs = tuple(inner.outputs)
        self.rate_hz = float(rate_hz if rate_hz is not None else inner.rate_hz)
        self.grace_s = getattr(inner, "grace_s", 0.0)
        self.stride = int(stride)
        self.crop_hw = crop_hw

    def _window(self, h: int, w: int):
        ch, cw = self.crop_hw
        top, left = (h - ch) // 2, (w - cw) // 2
        s = self.stride
        return top, left, (slice(top, top + ch, s), slice(left, left + cw, s))

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        outs = self.inner.step(inp, now_ns)
        self.note = getattr(self.inner, "note", "")
        res = []
        for o in outs:
            if o.key == "camera.rgbd" and o.arrays:
                h, w = o.arrays["rgb"].shape[:2]
                top, left, win = self._window(h, w)
                s = self.stride
                rgb = np.ascontiguousarray(o.arrays["rgb"][win])
                depth = np.ascontiguousarray(o.arrays["depth"][win])
                f = dict(o.fields)
                f.update(width=int(rgb.shape[1]), height=int(rgb.shape[0]),
                         fx=float(f["fx"]) / s, fy=float(f["fy"]) / s,
                         cx=(float(f["cx"]) - left) / s, cy=(float(f["cy"]) - top) / s)
                o = Out(o.key, f, {"rgb": rgb, "depth": depth}, o.valid, o.stamp_ns, o.params)
            elif o.key == "sim.labels" and o.arrays:
                h, w = o.arrays["labels"].shape[:2]
                _, _, win = self._window(h, w)
                o = Out(o.key, o.fields, {"labels": np.ascontiguousarray(o.arrays["labels"][win])}, o.valid,
                        o.stamp_ns, o.params)
            res.append(o)
        return res


@dataclass
class RunSpec:
    route: str
    split: str  # "trainval" or "test"
    condition: str
    run_seed: int
    section: tuple[int, int] | None = None  # drive only route points first..last, from standstill at the first
    agents: str = "static"  # drivers_mock.agents.MODES
    trouble: tuple[str, ...] = ()  # sensor trouble (drivers_mock.trouble effect names), sorted; () for none

    @property
    def stem(self) -> str:
        from drivers_mock.trouble import tag

        stem = f"{self.route}_{self.condition}_r{self.run_seed}"
        stem = stem if self.section is None else f"{stem}_p{self.section[0]:02d}-{self.section[1]:02d}"
        # a drive among moving agents, or with sensor trouble, is another recording than today's: it never skips
        # for one of them
        stem += "_moving" if self.agents == "moving" else ""
        return stem + (f"_trouble-{tag(self.trouble)}" if self.trouble else "")


# Which moving agents the recording expert yields to (collect_run's expert_sees; drivers_mock.expert.ExpertOptions)
EXPERT_SEES = ("camera", "all")

# `--starts obstacles`: where a drive may start at standstill behind something in the lane
OBSTACLE_AHEAD_M = (4.0, 14.0)  # along the lane from the start point (nothing is placed within 4 m of a start)
OBSTACLE_LATERAL_M = 1.8  # centre within this of the lane centre: the vehicle must go round it
SECTION_POINTS = 2  # route points driven after the start (~24 m: past the obstacle, then back in the lane)


def obstacle_starts(world, route_name: str, run_seed: int, *, ahead_m=OBSTACLE_AHEAD_M,
                    lateral_m: float = OBSTACLE_LATERAL_M, points: int = SECTION_POINTS) -> list[tuple[int, int]]:
    """The route sections (first, last route point) that start at standstill with a parked car or a person in the
    lane ahead, in the scene that run would have (placement keeps each start itself clear, as for every run).

    Why: a drive of the whole route starts from standstill once, and mostly on a clear lane; the model then
    learns that a standing vehicle drives straight on. On the test routes, and after every safety-driver
    intervention, it starts from standstill right behind the obstacle it has to go round."""
    from drivers_mock.primitives import compile_objects
    from drivers_mock.scene import place_variation

    route = world.route(route_name)
    static = compile_objects(world.objects)
    path = route.path_xy
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    out = []
    for k in range(1, len(route.xy) - 1):  # k = 0 is the drive of the whole route
        i0 = route.path_index(k)
        ahead = (s >= s[i0] + ahead_m[0]) & (s <= s[i0] + ahead_m[1])
        if not ahead.any():
            continue
        lane = path[ahead]
        placed = place_variation(world, run_seed, static, [tuple(route.xy[k])])
        centres = np.array([o["center"] if "center" in o else o["at"] for o in placed], dtype=np.float64)
        if len(centres) == 0:
            continue
        d = np.linalg.norm(centres[:, None, :] - lane[None, :, :], axis=2).min(axis=1)
        if (d < lateral_m).any():
            out.append((k, min(k + points, len(route.xy) - 1)))
    return out


PROTOCOL_SEEDS = {"trainval": (0,), "test": (1, 2, 3)}


def protocol(world, splits=("trainval", "test"), routes=None, conditions=CONDITIONS, runs=None,
             seeds=None, starts: str = "route") -> list[RunSpec]:
    """The paper's protocol: train-val routes once per condition (seed 0), test routes 3x (seeds 1, 2, 3).
    ``routes``: names or 0-based indices within each split; ``runs``: limit the runs per route; ``seeds``: run
    these run seeds instead (more drives of the same routes with other parked cars, people, noise: the paper's
    train-val routes were driven on one day per condition, so a second day is a second seed); ``starts``:
    "route" drives each whole route, "obstacles" instead the short sections of it that start at standstill
    behind an obstacle (:func:`obstacle_starts`)."""
    if starts not in ("route", "obstacles"):
        raise ValueError(f"starts must be 'route' or 'obstacles', got {starts!r}")
    out = []
    for split in splits:
        names = world.route_names(split)
        chosen = select_routes(names, routes) if routes else names
        seeds_here = list(PROTOCOL_SEEDS[split] if seeds is None else seeds)
        if runs is not None:
            seeds_here = seeds_here[:runs] if split == "test" else seeds_here
        for name in chosen:
            for cond in conditions:
                for seed in seeds_here:
                    if starts == "route":
                        out.append(RunSpec(name, split, cond, seed))
                    else:
                        out.extend(RunSpec(name, split, cond, seed, sec)
                                   for sec in obstacle_starts(world, name, seed))
    return out


def parse_seeds(text: str) -> tuple[int, ...]:
    """``--seeds``: comma-separated non-negative integers, each once."""
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    if not items or not all(t.isdigit() for t in items):
        raise argparse.ArgumentTypeError(f"--seeds wants comma-separated non-negative integers, got {text!r}")
    seeds = tuple(int(t) for t in items)
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"--seeds lists a seed twice: {text!r}")
    return seeds


def select_routes(names: list[str], spec) -> list[str]:
    """``spec``: comma-separated names or 0-based indices (or a list of them); unknown names are skipped."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out = []
    for it in items:
        it = str(it).strip()
        if not it:
            continue
        if it.isdigit():
            i = int(it)
            if i >= len(names):
                raise ValueError(f"route index {i} out of range (there are {len(names)}: {', '.join(names)})")
            out.append(names[i])
        elif it in names:
            out.append(it)
    return out


def collect_run(world, spec: RunSpec, path: Path, *, store: tuple[int, int] | None = (128, 256),
                camera_hz: float = 4.0, max_s: float = 600.0, tail_s: float = 3.5, cache_dir=None,
                compression_level: int = 3, expert_sees: str = "camera") -> dict:
    """Drive one run with the expert and record it to ``path``. Returns a summary dict. ``expert_sees``
    (``EXPERT_SEES``): which moving agents the expert yields to, those the camera has shown it or all of them."""
    if expert_sees not in EXPERT_SEES:
        raise ValueError(f"expert_sees must be one of {', '.join(EXPERT_SEES)}, got {expert_sees!r}")
    from bus.lockstep import Lockstep
    from bus.mcap_io import McapWriter

    t0 = time.perf_counter()
    sim = _run_sim(world, spec, cache_dir)
    ls = Lockstep()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".mcap.part")
    w = McapWriter(tmp, level=compression_level)
    try:
        return _drive_and_record(world, spec, sim, ls, w, tmp, path, store=store, camera_hz=camera_hz, max_s=max_s,
                                 tail_s=tail_s, t0=t0, expert_sees=expert_sees)
    except BaseException:
        # interrupted (Ctrl-C, SIGTERM) or failed: an expert drive cut short is not a run of the protocol, so
        # nothing is left under the run's name; the next `deepipc collect` records it again
        try:
            w.close()
        finally:
            tmp.unlink(missing_ok=True)
        raise


def _run_sim(world, spec: RunSpec, cache_dir):
    """The simulated devices of one run: its route (or section), condition, run seed, agents and sensor trouble
    (the world file's scenario adds its own)."""
    from drivers_mock.sim import build_sim

    route = world.route(spec.route)
    if spec.section is not None:
        route = route.section(*spec.section)
    return build_sim(world, route=route, condition=spec.condition, run_seed=spec.run_seed, cache_dir=cache_dir,
                     agents=spec.agents, trouble=spec.trouble)


def _add_plant(ls, sim, *, camera) -> None:
    """The run's device cores into ``ls`` for an expert drive: the camera as ``camera(core)`` makes it (None: no
    camera, the expert drives from the map), the WHILL told that no autonomy command comes."""
    for core in sim.cores:
        if core is sim.camera:
            if camera is None:
                continue
            core = camera(core)
        if core is sim.whill:  # the expert drives with the joystick: no autonomy command comes, by design
            core.intermittent = (*core.intermittent, "cmd")
        ls.add(core)


def expert_drive(world, spec: RunSpec, *, max_s: float, cache_dir=None) -> dict:
    """Whether the expert completes this run's route (same world, run seed, parked cars and agents) within ``max_s``
    simulated seconds: the check that a route is drivable at all before a model is scored on it. No camera, nothing
    recorded (the expert drives from the map), so it costs a few seconds."""
    from drivers_mock.expert import ExpertCore
    from bus.lockstep import Lockstep

    t0 = time.perf_counter()
    sim = _run_sim(world, spec, cache_dir)
    ls = Lockstep()
    _add_plant(ls, sim, camera=None)
    expert = ExpertCore(sim.route, sim.scene)
    ls.add(expert)
    ls.run_until(int(max_s * NS), stop=lambda: expert.done)
    return {"completed": bool(expert.done), "sim_s": ls.now_ns / NS, "wall_s": time.perf_counter() - t0}


def _drive_and_record(world, spec, sim, ls, w, tmp: Path, path: Path, *, store, camera_hz, max_s, tail_s,
                      t0, expert_sees) -> dict:
    from drivers_mock.expert import CAMERA_VIEW_DEG, ExpertCore, ExpertOptions
    from deepipc.route import GeoRoute
    from nodes.localization import LocalizationCore
    from bus.mcap_io import RecordingWriter

    rw = RecordingWriter(w)
    counts: dict[str, int] = {}

    def tap(m, t_ns):
        rw.write(m.key, m.payload, m.attachment, t_ns)
        counts[m.name] = counts.get(m.name, 0) + 1

    ls.tap(tap)
    stride = CROP_HW[0] // store[0] if store else None
    _add_plant(ls, sim, camera=lambda cam: CroppedCamera(cam, stride, camera_hz) if store else _rate(cam, camera_hz))
    loc = LocalizationCore(GeoRoute(spec.route, sim.route.latlon))
    ls.add(loc)
    view = CAMERA_VIEW_DEG if expert_sees == "camera" else None
    expert = ExpertCore(sim.route, sim.scene, ExpertOptions(yield_view_deg=view))
    ls.add(expert)
    end_ns = int(max_s * NS)
    ls.run_until(end_ns, stop=lambda: expert.done)
    done = expert.done
    if done:  # a few more seconds standing at the goal: the last frames get their +3 s targets
        ls.run_for(tail_s)
    meta = {"route": spec.route, "split": spec.split, "condition": spec.condition, "run_seed": spec.run_seed,
            "world_seed": getattr(world, "seed", None), "world_hash": world.content_hash,
            "store": "full" if store is None else f"{store[0]}x{store[1]}",
            "crop": f"{CROP_HW[0]}x{CROP_HW[1]}", "camera_hz": camera_hz, "completed": done,
            "sim_s": ls.now_ns / NS, "driver": "expert",
            "route_length_m": sim.route.length_m,
            "section": None if spec.section is None else list(spec.section), "agents": spec.agents,
            "sensor_trouble": sorted(sim.sensor_trouble), "expert_sees": expert_sees}
    w.add_metadata(METADATA_NAME, meta)
    w.close()
    os.replace(tmp, path)
    meta.update(wall_s=time.perf_counter() - t0, bytes=path.stat().st_size, frames=counts.get("camera.rgbd", 0),
                path=str(path))
    return meta


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def _rate(core: Core, hz: float) -> Core:
    core.rate_hz = float(hz)
    return core


# -- CLI -------------------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    from drivers_mock.agents import add_agents_arg
    from drivers_mock.cli_args import add_world_source
    from drivers_mock.trouble import add_trouble_arg

    p.add_argument("--out", default="data/recordings", help="folder for the MCAP files (default data/recordings)")
    add_world_source(p)
    p.add_argument("--split", choices=("trainval", "test", "all"), default="all")
    p.add_argument("--routes", default=None, help="route names or 0-based indices within each split, comma-separated")
    p.add_argument("--conditions", default="noon,evening")
    p.add_argument("--runs", type=int, default=None, help="test runs per route and condition (default 3)")
    p.add_argument("--seeds", type=parse_seeds, default=None,
                   help="run seeds to drive, comma-separated (default: the protocol's, 0 for train-val and 1,2,3 "
                        "for test); e.g. --split trainval --seeds 10 adds a second drive of every train-val route")
    p.add_argument("--starts", choices=("route", "obstacles"), default="route",
                   help="route: drive each whole route (default); obstacles: drive instead the ~24 m sections of "
                        "it that start at standstill with a parked car or a person in the lane ahead")
    add_agents_arg(p, "files end in _moving")
    add_trouble_arg(p, "every run (files end in _trouble-<spec>)")
    p.add_argument("--expert-sees", choices=EXPERT_SEES, default="camera",
                   help="which moving agents the expert yields to: camera (default), those in the model's camera "
                        "view lately or beside it, so that every stop it records has a reason in the frames; all, "
                        "every agent wherever it is (the recordings before this option)")
    p.add_argument("--store", type=parse_store, default=(128, 256),
                   help="camera storage: HxW of the strided 512x1024 centre crop (default 128x256) or 'full'")
    p.add_argument("--camera-hz", type=float, default=4.0, help="camera render rate (default 4 = the data set)")
    p.add_argument("--max-s", type=float, default=600.0, help="simulated seconds per run at most (default 600)")
    p.add_argument("--overwrite", action="store_true", help="re-record runs whose file exists")
    p.add_argument("--json", action="store_true", help="print one JSON summary line at the end")


def run(args: argparse.Namespace) -> int:
    from drivers_mock.cli_args import world_from_args

    # its own progress at info; the cores' input-freshness chatter (every run starts with inputs still waiting)
    # only when it is a warning
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    log.setLevel(logging.INFO)
    world = world_from_args(args)
    splits = ("trainval", "test") if args.split == "all" else (args.split,)
    conds = tuple(c.strip() for c in args.conditions.split(",") if c.strip())
    specs = [replace(s, agents=args.agents, trouble=tuple(sorted(args.sensor_trouble)))
             for s in protocol(world, splits, args.routes, conds, args.runs, args.seeds, args.starts)]
    out = Path(args.out)
    summaries = []
    t0 = time.perf_counter()
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        for i, spec in enumerate(specs):
            path = out / spec.split / f"{spec.stem}.mcap"
            if path.exists() and not args.overwrite:
                print(f"[{i + 1}/{len(specs)}] {path} exists, skipped", flush=True)
                continue
            s = collect_run(world, spec, path, store=args.store, camera_hz=args.camera_hz, max_s=args.max_s,
                            cache_dir=args.world_cache, expert_sees=args.expert_sees)
            summaries.append(s)
            print(f"[{i + 1}/{len(specs)}] {spec.stem}: {'completed' if s['completed'] else 'NOT completed'} in "
                  f"{s['sim_s']:.0f} s simulated, {s['wall_s']:.0f} s wall, {s['frames']} frames, "
                  f"{s['bytes'] / 1e6:.1f} MB -> {path}", flush=True)
    except KeyboardInterrupt:
        print(f"interrupted: {len(summaries)} runs recorded; the run in progress was discarded "
              f"(run the same command again to go on)", file=sys.stderr, flush=True)
        return 130
    finally:
        signal.signal(signal.SIGTERM, old_term)
    total = {"runs": len(summaries), "frames": sum(s["frames"] for s in summaries),
             "bytes": sum(s["bytes"] for s in summaries), "wall_s": time.perf_counter() - t0,
             "completed": sum(bool(s["completed"]) for s in summaries)}
    print(f"collected {total['runs']} runs, {total['frames']} frames, {total['bytes'] / 1e9:.2f} GB in "
          f"{total['wall_s']:.0f} s", flush=True)
    if args.json:
        print(json.dumps(total))
    return 0 if total["completed"] == total["runs"] else 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="deepipc collect", description=__doc__.split("\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
