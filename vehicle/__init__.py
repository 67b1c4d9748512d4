"""Facts about the vehicle, in one place: the WHILL base's geometry, speed setting, command hold and what a drive
command means (``vehicle.whill``), and its serial framing and command ids (``vehicle.whill_wire``, spoken by the real
bridge and the device emulator alike).

Plain numbers and pure functions on the standard library only, so that every layer can import them: the model's
control (``deepipc.control``), the data set (``study.dataset_build``), the simulated plant (``drivers_mock``) and
the real bridge (``drivers.whill``). This package imports nothing of the project.
"""
