"""The simulated study: what the paper did with its vehicle, done in the simulated town (``drivers_mock``).

- ``collect`` (``deepipc collect``): the expert drives the routes in lockstep, every run recorded as MCAP;
- ``dataset_build``: recordings (simulated or real) -> the model's sample cache; ``train_cmd`` (``deepipc train``);
- ``eval_offline`` (``deepipc eval-offline``, Table 3) and ``eval_online`` (``deepipc eval-online``, Table 4);
- ``compare`` (``deepipc compare``): models side by side on the same test drives (Tables 2, 3 and 4);
- ``authors_parity`` (``deepipc authors-parity``): the paper-size baselines against the authors' model code;
- ``process_replay``: the pipeline's pure cores fed recorded inputs, compared with committed references.

This is the only layer that joins the model (``deepipc``), the pipeline's cores (``nodes``) and the simulator
(``drivers_mock``); nothing in those imports it.
"""
