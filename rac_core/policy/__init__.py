"""Flow-matching MM-DiT action-chunk policy: configuration, network, objective, training, inference.

- ``config``: ``PolicyConfig``, the named presets (``paper``, ``sim-small``, ``tiny``) and the
  per-part parameter breakdown;
- ``model``: ``FlowMMDiT``, the velocity network;
- ``flow``: the conditional flow-matching loss and the 10-step Euler sampler;
- ``normalize``: per-feature statistics stored with every checkpoint;
- ``trainer``: AdamW training with resume and DDP, on ``train_config`` (``TrainConfig``),
  ``checkpoint`` (atomic checkpoint files), ``training_data`` (sample order, action frame,
  collate) and ``distributed`` (the process group);
- ``recipes``: each preset's training settings;
- ``inference``: ``FlowPolicy``, a checkpoint behind the runtime's ``Policy`` interface.

The package itself imports none of them: ``config``, ``train_config`` and ``recipes`` are plain
Python, and the API reads them to check an experiment's training settings without loading torch
(about 400 MiB) into a process that never trains. Import what you use from its module.
"""
