"""Cost of transport from terrain features (doc 003; docs/COT.md).

``signal`` (CoT per stride), ``features`` (colour and geometric features per position), ``store``
(georeferenced feature store with delayed pairing), ``igmn`` (incremental Gaussian mixture
network), ``learners`` (SVR, regression tree, IGMN, Hoeffding tree; safetensors + JSON), ``dataset``
(robot-view clouds and aerial scans), ``train`` / ``evaluate`` (online replay, Table I) and
``aerial`` (CoT maps of a whole area).
"""
