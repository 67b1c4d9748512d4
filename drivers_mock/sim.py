"""All four mock devices of one simulated run, built together around one shared scene.

    sim = build_sim(route="test_02", condition="evening", run_seed=1)
    ls = Lockstep()
    for core in sim.cores:          # the WHILL first: it publishes the pose the others read at the same instant
        ls.add(core)

``build_mocks(...)`` returns just the cores (``[MockWhill, MockCamera, MockGnss, MockImu]``). Each core gets its
own noise stream derived from the ``run_seed``, so a run is reproducible and two runs differ in obstacles,
exposure and noise. The same parameters given to the four ``python -m drivers_mock.<device>`` processes build the
same run over Zenoh. ``trouble`` (a ``drivers_mock.trouble`` spec, ``"all"`` or ``"gnss.multipath,camera.blur"``)
adds sensor trouble, as ``--sensor-trouble`` does to the processes; a world file's scenario adds its own.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

from drivers_mock.camera import MockCamera, camera_trouble
from drivers_mock.cli_args import SimPlace, place_from
from drivers_mock.gnss import GnssOptions, MockGnss
from drivers_mock.imu import ImuOptions, MagneticField, MockImu, metal_of_scene
from drivers_mock.lighting import lighting
from drivers_mock.render import ZED_HD720, CameraModel, Renderer, RenderOptions
from drivers_mock.sky import SkyView
from drivers_mock.trouble import of_device, parse_spec
from drivers_mock.whill import MockWhill
from drivers_mock.world import WorldRoute, World, resolve_world
from bus.core import Core

DEVICES = ("whill", "camera", "gnss", "imu")


@dataclass
class Sim:
    place: SimPlace
    condition: str
    run_seed: int
    whill: MockWhill | None = None
    camera: MockCamera | None = None
    gnss: MockGnss | None = None
    imu: MockImu | None = None
    cores: list[Core] = field(default_factory=list)
    sensor_trouble: frozenset[str] = frozenset()  # the run's effects: those asked for and the world's scenario

    @property
    def world(self) -> World:
        return self.place.world

    @property
    def route(self) -> WorldRoute:
        return self.place.route

    @property
    def scene(self):
        return self.place.scene


def build_sim(world: World | None = None, route: str | WorldRoute | None = None, condition: str = "noon",
              run_seed: int = 0, *, world_seed: int | None = None, world_file: str | Path | None = None,
              start_pose: tuple[float, float, float] | None = None, gnss: GnssOptions = GnssOptions(),
              imu: ImuOptions = ImuOptions(), render: RenderOptions = RenderOptions(),
              camera: CameraModel = ZED_HD720, devices: tuple[str, ...] = DEVICES,
              cache_dir: str | Path | None = None, trouble: str | Iterable[str] = (),
              agents: str = "static") -> Sim:
    """The mocks of a run. ``world`` (or ``world_file``, or ``world_seed``; default: the default town), the route
    (default: the first train-val route; the vehicle starts at its first point facing the second unless
    ``start_pose`` is given), the lighting ``condition``, the ``run_seed`` and the ``agents`` (``moving`` or
    ``static``, as ``--agents``)."""
    unknown = set(devices) - set(DEVICES)
    if unknown:
        raise ValueError(f"unknown device(s) {', '.join(sorted(unknown))}; known: {', '.join(DEVICES)}")
    world = world or resolve_world(world_file, world_seed, cache_dir)
    effects = parse_spec(trouble, "trouble") | world.sensor_trouble
    place = place_from(world, route, run_seed, start_pose, cache_dir, agents)
    sim = Sim(place, condition, run_seed, sensor_trouble=effects)
    if "whill" in devices:
        sim.whill = MockWhill(place.scene, place.start_pose, seed=run_seed)
    if "camera" in devices:
        sim.camera = MockCamera(Renderer(place.scene, lighting(condition, run_seed), camera, render, seed=run_seed),
                                camera_trouble(of_device(effects, "camera"), camera, condition, run_seed))
    if "gnss" in devices:
        gnss = replace(gnss, trouble=gnss.trouble | of_device(effects, "gnss"))
        sim.gnss = MockGnss(world.origin, gnss, seed=run_seed, sky=SkyView(world) if gnss.trouble else None)
    if "imu" in devices:
        field_ = MagneticField.of_world(world)
        metal = metal_of_scene(place.scene, field_, run_seed) if "mag.disturbance" in effects else None
        sim.imu = MockImu(field_, imu, seed=run_seed, metal=metal)
    sim.cores = [c for c in (sim.whill, sim.camera, sim.gnss, sim.imu) if c is not None]
    return sim


def build_mocks(world: World | None = None, route: str | WorldRoute | None = None, condition: str = "noon",
                run_seed: int = 0, **kw) -> list[Core]:
    """The mock cores of a run, the WHILL first (see ``build_sim`` for the parameters)."""
    return build_sim(world, route, condition, run_seed, **kw).cores
