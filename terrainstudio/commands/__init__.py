"""The commands of the ``terrainstudio`` CLI that work on a data folder through the
:class:`~terrainstudio.workspace.Workspace` (the same methods the HTTP API calls): ``infer``,
``export-labels`` / ``import-labels``, ``holds-dataset`` / ``export-holds`` / ``import-holds``,
``log-rerun``. This layer sits above ``workspace`` (beside ``server``)."""
