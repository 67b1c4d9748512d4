"""The bus: everything a process needs to be one node of the pipeline over Eclipse Zenoh. It knows no model, no
simulator and no device (``tests/test_import_rules.py`` checks it).

- the contract: ``keys`` (the key table, the one place a key is spelled, with rates and budgets), ``messages``
  (every message schema), ``codec`` (encode/decode with every rejection named);
- a node: ``core`` (pure cores and the runner that feeds them fresh, valid inputs), ``freshness`` (alive, at rate,
  valid), ``shell`` (the thin Zenoh shell around a core: ``node_main``), ``standby`` (the warm-standby protocol),
  ``lockstep`` (the same cores on a simulated clock, through the same codec);
- sessions: ``session`` (Zenoh sessions with tuned, loopback-safe defaults and the zenoh-python flags), ``shm``
  (large payloads through one reused shared-memory provider), ``router``
  (``deepipc router``), ``security`` (certificates, TLS settings, the real-devices-need-TLS rule), ``acl`` (roles
  and the router's access control built from the process list);
- files: ``mcap_io`` (the recording format), ``recording_check`` (is this a recording?), ``files`` (atomic JSON writes,
  a node's restart state in the run folder).
"""
