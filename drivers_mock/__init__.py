"""The simulated world and the mock devices: camera, RTK-GNSS, 9-axis IMU and the WHILL base.

Each mock publishes exactly the keys and messages of its real device bridge, so a real bridge swaps in for it.

World:   world (file format, loading, routes) <- town (procedural generation) + routes (route planning);
         raster (ground grids, cached), primitives (objects as solids), scene (a run's obstacles, collisions)
         <- agents (moving pedestrians, cyclists and cars: where each is at a time).
Camera:  render (one frame) <- raycast (objects), materials (textures), lighting (noon / evening).
Devices: whill (plant) <- kinematics, vehicle.whill (what a command means, shared with the real WHILL bridge); gnss
         <- sky; imu <- sensing.heading_filter (shared with the real IMU bridge), magnetics; camera <-
         camera_trouble; each with ``main`` for ``python -m drivers_mock.<device>`` and a pure core for lockstep;
         trouble names their sensor trouble (world reads a scenario's). Nothing here imports ``drivers``.
Runs:    sim.build_sim / build_mocks (all four cores around one scene); cli_args (shared options);
         world_cmd (``deepipc world`` pictures) <- pictures; testing (worlds for tests).
"""
