"""The project's own PyTorch/numpy reference of DiffClone (shared/docs/diffclone-model.md).

unet: ConditionalUnet1D with the original state-dict names.  schedulers: DDPM/DDIM as in
diffusers 0.21.4.  encoders: torchvision ResNets, preprocessing, BatchNorm folding.
pipeline: the inference loop.  safe_load: loading user files without executing code.
infer: architecture inference and key checks.  run_config: the hydra.yaml the exporter reads.
"""
