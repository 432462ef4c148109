"""Training (`segprep train`, `eval`, `predict`), one concern per module:

- `config`: every setting of a run (`TrainConfig`), resolved from options, a config file and a saved run
- `run_dir`: the file names of a run directory
- `data`: the dataset of scans with their rays and segment ids, the mixed labeled / unlabeled sampler, collate
- `model`: Cylinder3D with the NeRF head (`SegmentationModel`), the inference model's save and load
- `losses`: cross-entropy, Lovasz-softmax and the paper's combined loss
- `pseudo_labels`: the SAM confidence sampler, no-sam and perspective pseudo-labels
- `objective`: the loss of one batch per mode (which terms, on which logits and targets), what a step logs
- `engine`: the training loop (`train`): checkpoints, resume, stop signals, DDP
- `validation`, `evaluate`, `predict`: LiDAR-only inference, mIoU, predictions in the dataset's label format
- `distributed`: torchrun / DDP set-up
- `device`: the device, the sparse-convolution backend, autocast, deterministic algorithms
"""
