"""The files of a training run directory (`segprep train --out RUN_DIR`), by name. Free of torch, so that a
command can check a run directory before importing it."""

CONFIG_NAME = "config.json"  # every setting of the run (segprep.train.config)
CHECKPOINT_NAME = "checkpoint.pt"  # the training state, NeRF head included (segprep.train.engine)
MODEL_NAME = "model.pt"  # the inference model: backbone + voxel head (segprep.train.model)
METRICS_NAME = "metrics.jsonl"  # a line per step
VAL_NAME = "val.jsonl"  # a line per validation (--val-every; segprep.train.validation)
BEST_MODEL_NAME = "model_best.pt"  # the inference model of the best validation so far
LOCK_NAME = ".segprep-train.lock"  # flock'ed by the run's rank 0 (a second train on the directory is refused)
