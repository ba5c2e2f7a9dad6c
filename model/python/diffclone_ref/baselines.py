"""The paper's baselines (docs/baselines.md): TOTO's BC MLP and VINN, as reference code.

- BC: an MLP from the normalized observation (joints + embedding) to the normalized action
  chunk (horizon * action_dim), ReLU after every hidden layer, MSE loss; unnormalized with the
  same mean/std normalizer as the diffusion models. `BCMlp`'s state-dict keys are
  `layers.<i>.weight` / `layers.<i>.bias`, stored in a .bin as `bc_mlp.layers.<i>.*`.
- VINN: kernel-weighted k nearest neighbours over the training set's embeddings (raw, the
  embedding part of the observation only), chunk = sum_i w_i a_i / sum_i w_i with
  w_i = exp(-||e - e_i||^2), computed as exp(-(d_i^2 - min_j d_j^2)). Ties go to the lower index.

Both checkpoints (what train_bc.py and build_vinn.py write, export.py --bc / --vinn reads) are
torch zip files of plain dicts, read with torch.load(weights_only=True):

  bc.pth    {"kind": "bc_mlp", "hidden_dims": [512, 512], "joint_dim": 7, "embedding_dim": E,
             "horizon": 16, "action_dim": 7, "execute_steps": 8,
             "model": {layers.<i>.weight, layers.<i>.bias},
             "stats": {inp_mean [obs_dim], inp_std, out_mean [horizon * action_dim], out_std},
             ... (optional: "epoch", "training": {...})}
  vinn.pth  {"kind": "vinn", "k": 5, "joint_dim": 7, "embedding_dim": E, "horizon": 16,
             "action_dim": 7, "execute_steps": 8,
             "keys": [N, E] float32, "values": [N, horizon * action_dim] float32 (raw targets)}
"""
import numpy as np
import torch

BC_KIND, VINN_KIND = "bc_mlp", "vinn"
STATS_KEYS = ("inp_mean", "inp_std", "out_mean", "out_std")
# The C++ reader's bounds (model/model_config.cc).
MAX_VINN_KEYS = 1 << 24
MAX_VINN_K = 4096
MAX_HIDDEN_LAYERS = 16


class BCMlp(torch.nn.Module):
    """Linear layers in_dim -> hidden_dims... -> out_dim, a ReLU after each hidden one."""

    def __init__(self, in_dim, out_dim, hidden_dims):
        super().__init__()
        dims = [int(in_dim), *[int(h) for h in hidden_dims], int(out_dim)]
        self.layers = torch.nn.ModuleList(
            torch.nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))

    def forward(self, x):
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i + 1 < len(self.layers):
                x = torch.relu(x)
        return x


def bc_shapes(in_dim, out_dim, hidden_dims):
    """{state-dict key: shape} of BCMlp(in_dim, out_dim, hidden_dims)."""
    dims = [int(in_dim), *[int(h) for h in hidden_dims], int(out_dim)]
    shapes = {}
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        shapes[f"layers.{i}.weight"] = (b, a)
        shapes[f"layers.{i}.bias"] = (b,)
    return shapes


def bc_predict(model, stats, obs):
    """Raw observations [B, obs_dim] (joints, then embedding) -> chunks [B, horizon * action_dim]
    in the robot's units: normalize, the MLP, unnormalize (float32, as the server)."""
    obs = torch.as_tensor(obs, dtype=torch.float32)
    st = {k: torch.as_tensor(stats[k], dtype=torch.float32).flatten() for k in STATS_KEYS}
    with torch.no_grad():
        y = model((obs - st["inp_mean"]) / st["inp_std"])
        return st["out_mean"] + st["out_std"] * y


def vinn_neighbours(keys, embedding, k):
    """(indices nearest first, squared distances, normalized weights) for one embedding, in
    float64 (the reference the C++ search is checked against)."""
    keys = np.asarray(keys, np.float64)
    e = np.asarray(embedding, np.float64)
    d2 = ((keys - e) ** 2).sum(1)
    idx = np.lexsort((np.arange(len(d2)), d2))[:k]  # by distance, ties to the lower index
    w = np.exp(-(d2[idx] - d2[idx[0]]))
    return idx, d2[idx], w / w.sum()


def vinn_predict(keys, values, embeddings, k):
    """Embeddings [B, E] -> chunks [B, horizon * action_dim] (float64): sum_i w_i a_i."""
    values = np.asarray(values, np.float64)
    out = []
    for e in np.asarray(embeddings):
        idx, _, w = vinn_neighbours(keys, e, k)
        out.append(w @ values[idx])
    return np.stack(out)


def vinn_predict_batched(keys, values, embeddings, k, block=1024):
    """The same in float32 torch, many queries at once (validation in build_vinn.py): distances
    from one matrix product per block of queries, then topk."""
    keys = torch.as_tensor(keys, dtype=torch.float32)
    values = torch.as_tensor(values, dtype=torch.float32)
    q_all = torch.as_tensor(embeddings, dtype=torch.float32)
    key_norms = (keys * keys).sum(1)
    out = []
    for s in range(0, len(q_all), block):
        q = q_all[s:s + block]
        d2 = (q * q).sum(1, keepdim=True) + key_norms[None] - 2 * q @ keys.T
        d2, idx = torch.topk(d2.clamp_min(0), k, dim=1, largest=False)
        w = torch.exp(-(d2 - d2[:, :1]))
        w = w / w.sum(1, keepdim=True)
        out.append((w[:, :, None] * values[idx]).sum(1))
    return torch.cat(out).numpy()
