"""Small DiffClone-format checkpoints for the exporter tests (seconds, not minutes)."""
import os
import pickle
import subprocess
import sys

import torch

from diffclone_ref import encoders
from diffclone_ref.unet import ConditionalUnet1D, DiffusionAgentDecoder

PYTHON_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXPORT = os.path.join(PYTHON_DIR, "export.py")
# A small U-Net on a resnet18 embedding: global_cond_dim = 7 + 512.
UNET = {"input_dim": 7, "global_cond_dim": 519, "diffusion_step_embed_dim": 16,
        "down_dims": [16, 32], "kernel_size": 3, "n_groups": 4, "cond_predict_scale": True}
HORIZON = 8


def make_stats(seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = UNET["global_cond_dim"]
    act = HORIZON * UNET["input_dim"]
    return {"inp_mean": torch.randn(obs, generator=g), "inp_std": torch.rand(obs, generator=g) + 0.5,
            "out_mean": torch.randn(act, generator=g), "out_std": torch.rand(act, generator=g) + 0.5}


def make_decoder_state(seed=0, unet_cfg=UNET):
    torch.manual_seed(seed)
    unet = ConditionalUnet1D(**unet_cfg)
    return dict(DiffusionAgentDecoder(unet, **make_stats(seed)).state_dict())


def save_agent(path, decoder_state):
    torch.save({"epoch": 1, "optimizer": {}, "decoder": decoder_state}, path)


def save_stats(path, stats):
    with open(path, "wb") as f:
        pickle.dump(stats, f)


def make_encoder_state(arch="resnet18", head="none", seed=1):
    torch.manual_seed(seed)
    model = encoders.build_encoder(arch, head)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_var.uniform_(0.5, 2.0)
                m.running_mean.normal_(0.0, 0.1)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0.0, 0.1)
    return model, dict(model.state_dict())


def write_config(path, n_groups=UNET["n_groups"], extra=""):
    with open(path, "w") as f:
        f.write(f"agent:\n  type: diffusion\n  in_dim: 519\n  out_dim: 56\n  H: {HORIZON}\n"
                f"  unet:\n    n_groups: {n_groups}\n{extra}")


def run_export(*args):
    """(returncode, stdout + stderr) of export.py run as a user would."""
    p = subprocess.run([sys.executable, EXPORT, *args], stdout=subprocess.PIPE,
                       stderr=subprocess.STDOUT, text=True)
    return p.returncode, p.stdout
