"""The pipeline's processes and the tools that run beside them. Each node is a pure core plus a thin shell
(``bus.shell.node_main``); none imports the simulator (``drivers_mock``) or the study (``study``).

- driving: ``localization`` (route points in the vehicle frame), ``inference`` (the model at 4 Hz), ``actuator``
  (the control policy, the last line of defence), ``monitor`` (the drive's summary and pictures);
- running them: ``launch`` / ``supervisor`` (``deepipc launch``: the process list, restarts, warm standbys),
  ``launch_request`` (what the launcher may be asked), ``start_failures`` (the crash-loop rule), ``swap``
  (``deepipc swap``: make-before-break device changes);
- tools: ``recorder`` (``deepipc record``), ``replay`` (``deepipc replay``), ``inspect`` (``deepipc nodes|hz|echo``),
  ``foxglove`` (``deepipc export-foxglove``), ``view`` (``deepipc view``: the live bus in Foxglove), both through
  ``foxglove_map`` (the one mapping to Foxglove's schemas), ``cli`` (the ``deepipc`` command; ``python -m nodes``).
"""
