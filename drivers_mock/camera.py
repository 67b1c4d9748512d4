"""Mock ZED camera: renders what the vehicle sees from the true pose, 10 Hz.

Publishes ``camera.rgbd`` exactly as the ZED bridge will (BGR colour, metric depth along the optical axis with the
ZED's invalid codes, HD720 intrinsics and the stereo baseline) and, in simulation only, ``sim.labels``: the
ground-truth classes of the same frame (same stamp, ``camera_seq`` = the frame's seq). The pose is moved forward
from the last ``sim.pose`` to the capture time along its arc, so a frame shows where the vehicle is, not where it
was at the last pose message; the moving agents are drawn where they are at the plant's ``sim_time_ns`` moved forward
the same way.

Camera trouble (``--camera-trouble exposure,blur,drops`` or ``--sensor-trouble``) is applied to the rendered frame
by ``drivers_mock.camera_trouble``; a dropped frame is neither rendered nor published, and without trouble the
frames are those of before.

Run it as a process with ``python -m drivers_mock.camera`` (options: ``--help``).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

from drivers_mock.camera_trouble import CameraTrouble, CameraTroubleOptions
from drivers_mock.cli_args import add_world_args, place_from_args
from drivers_mock.lighting import lighting
from drivers_mock.pose import pose_at
from drivers_mock.render import CameraModel, Renderer, RenderOptions, ZED_HD720
from drivers_mock.trouble import EFFECTS, add_trouble_arg, device_option_type, of_device, run_effects
from bus.core import Core, Inputs, Out


class MockCamera(Core):
    name = "mock_camera"
    inputs = {"pose": "sim.pose"}
    outputs = ("camera.rgbd", "sim.labels")
    rate_hz = 10.0

    def __init__(self, renderer: Renderer, trouble: CameraTrouble | None = None):
        super().__init__()
        self.renderer = renderer
        self.trouble = trouble
        self.frames = 0
        self.captures = 0  # frames is what was published; with dropped frames, captures counts those too

    @property
    def camera(self) -> CameraModel:
        return self.renderer.cam

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        msg = inp.latest.get("pose")
        if msg is None:
            self.note = "waiting for sim.pose"
            return []
        p = pose_at(msg, inp.wall_ns)
        t = self.trouble
        self.captures += 1
        if t is not None and t.drop():
            self.counters["dropped_frames"] += 1
            self.note = f"frame dropped at ({p.x:.1f}, {p.y:.1f})"
            return []
        f = self.renderer.render(p.x, p.y, p.yaw, frame_index=self.captures - 1, t_s=p.sim_t_s)
        bgr = f.bgr if t is None else t.apply(f.bgr, p.omega)
        cam = self.camera
        stamp = inp.wall_ns
        seq = self.frames  # the runner numbers this core's camera.rgbd messages 0, 1, 2... as we do
        self.frames += 1
        self.note = f"frame {seq} at ({p.x:.1f}, {p.y:.1f})"
        return [
            Out("camera.rgbd", {"width": cam.width, "height": cam.height, "fx": cam.fx, "fy": cam.fy, "cx": cam.cx,
                                "cy": cam.cy, "baseline_m": cam.baseline_m, "frame_id": cam.frame_id,
                                "color_order": "bgr", "depth_unit": "m"},
                {"rgb": bgr, "depth": f.depth}, stamp_ns=stamp),
            Out("sim.labels", {"camera_seq": seq}, {"labels": f.labels}, stamp_ns=stamp),
        ]


def add_args(p: argparse.ArgumentParser) -> None:
    add_world_args(p)
    g = p.add_argument_group("mock camera")
    g.add_argument("--no-sensor-noise", action="store_true", help="no colour or depth noise")
    g.add_argument("--no-depth-artifacts", action="store_true", help="no stereo-occlusion or drop-out NaN")
    g.add_argument("--mount-height", type=float, default=ZED_HD720.mount_height_m,
                   help=f"camera height above the ground, m (default {ZED_HD720.mount_height_m})")
    g.add_argument("--camera-trouble", metavar="EFFECTS", type=device_option_type("camera"), default="",
                   help=f"comma-separated: {', '.join(EFFECTS['camera'])} or all (default: none)")
    add_trouble_arg(g)


def camera_trouble(effects: frozenset[str], cam: CameraModel, condition: str, seed: int) -> CameraTrouble | None:
    """The trouble of a run's camera (None without any): in the evening light it exposes twice as long."""
    if not effects:
        return None
    opt = CameraTroubleOptions(effects=effects, exposure_s=0.04 if condition == "evening" else 0.02)
    return CameraTrouble(opt, cam.fx, MockCamera.rate_hz, seed)


def build(args: argparse.Namespace) -> MockCamera:
    place = place_from_args(args)
    opts = RenderOptions(sensor_noise=not args.no_sensor_noise, depth_artifacts=not args.no_depth_artifacts)
    cam = replace(ZED_HD720, mount_height_m=args.mount_height)
    r = Renderer(place.scene, lighting(args.condition, args.run_seed), cam, opts, seed=args.run_seed)
    effects = of_device(run_effects(args, place.world, args.camera_trouble), "camera")
    return MockCamera(r, camera_trouble(effects, cam, args.condition, args.run_seed))


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    return node_main(MockCamera.name, build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
