"""The real device bridges: the WHILL (``whill`` <- ``whill_protocol``), the u-blox RTK-GNSS (``ublox`` <-
``ublox_protocol``), the Witmotion IMU (``witmotion`` <- ``witmotion_protocol``) and the ZED camera (``zed`` <-
``zed_stereo``); ``link`` (the serial port with reconnects), ``common`` (what the bridge cores share).

Each publishes exactly the keys and messages of its mock (``drivers_mock``), so either runs in the pipeline. This
package never imports the simulator; what both need lives in ``vehicle`` and ``sensing``. See README.md.
"""
