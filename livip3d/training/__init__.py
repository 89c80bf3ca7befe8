"""Helpers of the `livip3d.train`, `livip3d.evaluate` and `livip3d.visualize` command lines, one
concern per module:

* `seeds`: which synthetic scene a training step or an evaluation index reads (disjoint sets).
* `schedule`: the learning-rate schedule (linear warm-up, cosine annealing: torch's SequentialLR).
* `checkpoint`: saving / loading checkpoints (model, optimizer, step, config, RNG state).
* `distributed`: `torch.distributed` set-up when launched by ``torchrun``, cross-rank checks, and
  the DDP training check (``python -m livip3d.training.distributed``).
* `progress`: the training progress bar (tqdm).
* `prefetch`: synthetic scenes generated ahead, in a DataLoader worker process (default) or a thread.
* `cli_help`: the ``--help`` formatter of the command lines (each default stated once).
"""
