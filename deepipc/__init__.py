"""DeepIPC model library: the network and all its math. Never imports Zenoh.

Modules (import what you need; this package imports nothing itself, so numpy-only users such as the localization
node do not pay for torch):

- numpy only: ``config`` (presets ``paper``/``lite``/``tiny``), ``classes`` (20 classes, palette), ``geometry``
  (crop/resize, depth -> point cloud, invalid-depth codes), ``geodesy`` (eqs. 2-4), ``route`` (route-point
  switching), ``control`` (PID agents, Algorithm 1, Algorithm 2), ``observation`` (raw observation, preprocessing),
  ``synthetic`` (synthetic observations; its BatchNorm calibration imports torch when called), ``cpu`` (the CPU's
  model and instruction sets)
- torch: ``efficientnet`` (torchvision-compatible EfficientNet), ``unet`` (decoder), ``bev`` (BEV projection),
  ``model`` (DeepIPC), ``losses``, ``mgn``, ``metrics``, ``checkpoint``, ``flops``; the baselines
  ``aim_mt``, ``huang``; ``models`` (the registry choosing DeepIPC, AIM-MT or Huang by name)
- inference: ``inference`` (``Predictor``, ``Prediction``), ``backends`` (eager, ONNX Runtime, OpenVINO),
  ``single_graph`` (the baselines as one graph on ONNX Runtime and OpenVINO), ``precision`` (the precision chosen for this CPU, no torch)
"""
