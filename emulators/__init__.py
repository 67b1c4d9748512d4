"""Device emulators: the simulated world speaking each device's wire protocol on a pseudo-terminal, so the real
bridges (``drivers``) run in the closed loop without hardware.

The layer: each emulator is a mock device's core (``drivers_mock``) plus a wire encoder; it imports
``drivers_mock``, ``bus``, ``vehicle``, ``sensing``, ``units`` and the vendors' libraries, never the bridges
(``drivers``), so its messages are encoded independently of the parsers that read them (``tests/test_import_rules.py``);
the WHILL's framing, the same in both directions, is shared with its bridge from ``vehicle.whill_wire``.
"""
