#!/usr/bin/env python3
"""Converts DiffClone's checkpoint files into one `.bin` weights file (docs/weights-format.md).

Nothing from a checkpoint is ever executed: torch files are read with
torch.load(weights_only=True), the stats pickle through a tensors-only unpickler, the run config
with yaml.safe_load. Architectures are inferred from tensor shapes and every tensor is checked
against a reference model built from that inference; on any missing, unexpected or mis-shaped
tensor the export fails listing all of them.
"""
import argparse
import datetime
import hashlib
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import weights_format  # noqa: E402
from diffclone_ref import encoders, infer, run_config, safe_load, schedulers  # noqa: E402

NORMALIZER_KEYS = ("inp_mean", "inp_std", "out_mean", "out_std")
EXPORTER = "model/python/export.py"
UNET_ORDER = ("input_dim", "global_cond_dim", "diffusion_step_embed_dim", "down_dims",
              "kernel_size", "n_groups", "cond_predict_scale")

EPILOG = """\
inputs:
  --agent     DiffClone's Agent.pth (torch zip): {'epoch', 'optimizer', 'decoder': state_dict};
              the decoder holds inp_mean, inp_std, out_mean, out_std and model.<U-Net keys>.
              U-Net input_dim, global_cond_dim, diffusion_step_embed_dim, down_dims,
              kernel_size and cond_predict_scale are inferred from its shapes; horizon from
              out_mean (horizon * input_dim values); n_obs_steps from global_cond_dim / inp_mean.
  --stats     policy_stats.pkl: a plain pickle of torch tensors {inp_mean, inp_std, out_mean,
              out_std}; must agree with the decoder's (it fills in stats the decoder lacks).
  --encoder   MoCo checkpoint {'state_dict': {'module.encoder_q.*'}} (fc head dropped), a plain
              torchvision ResNet state dict (a 1000-way fc is dropped), or Deltas_Forced_MOCO
              (torchvision keys plus fc.0.*, fc.2.*: the deltas_mlp head). resnet18/34/50 is
              inferred from the blocks. BatchNorm is folded into the convolutions (float64).
              'none': no encoder in the file, the model takes embeddings (see --embedding-dim).
  --config    the run config, YAML (read with yaml.safe_load). Keys may be at the top level or
              under agent: / data:. All optional; each given value is checked:
                agent:
                  type: diffusion        # must name the diffusion (U-Net) agent
                  in_dim: 2055           # observation size per step (joints + embedding)
                  out_dim: 112           # action_dim or horizon * action_dim
                  H: 16                  # prediction horizon
                  n_obs_steps: 1
                  execute_steps: 8
                  unet: {down_dims: [256, 512, 1024], diffusion_step_embed_dim: 256,
                         kernel_size: 5, n_groups: 8, cond_predict_scale: true}
                scheduler:               # diffusers 0.21.4 fields + default, num_inference_steps, eta
                  num_train_timesteps: 100
                  beta_schedule: squaredcos_cap_v2
              n_groups cannot be seen in the shapes: it comes from the config, else 8.
              Scheduler default (DiffClone's): DDPM, 100 train steps, squaredcos_cap_v2,
              clip_sample true, epsilon, leading spacing, 50 inference steps.

--dtype f16|bf16 stores weights of rank >= 2 in that type; biases, GroupNorm parameters and the
normalizer stay f32. Exit status: 0 on success, 1 on any mismatch or invalid input (all
problems are listed on stderr), 2 on bad command-line arguments.
"""


class ExportError(Exception):
    pass


def parse_args(argv):
    p = argparse.ArgumentParser(
        prog="export.py", description="Export DiffClone checkpoints to a .bin weights file.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agent", required=True, metavar="Agent.pth", help="DiffClone agent checkpoint")
    p.add_argument("--stats", metavar="policy_stats.pkl", help="normalizer stats pickle (checked)")
    p.add_argument("--config", metavar="hydra.yaml", help="run config (format below)")
    p.add_argument("--encoder", required=True, metavar="ENC",
                   help="visual encoder checkpoint, or 'none'")
    p.add_argument("--embedding-dim", type=int, metavar="N",
                   help="with --encoder none: the embedding size (default 2048)")
    p.add_argument("--out", required=True, metavar="OUT.bin", help="weights file to write")
    p.add_argument("--dtype", choices=("f32", "f16", "bf16"), default="f32",
                   help="storage type of weight matrices/kernels (default f32: exact parity)")
    p.add_argument("--task", default="pour", help="task name in the metadata (default pour)")
    p.add_argument("--name", help="model name in the metadata (default: the task)")
    p.add_argument("--version", default="1", help="model version string (default 1)")
    p.add_argument("--execute_steps", "--execute-steps", type=int, dest="execute_steps",
                   help="actions executed per chunk (default: config's execute_steps, else 8)")
    p.add_argument("--scheduler-steps", "--scheduler_steps", type=int, dest="scheduler_steps",
                   help="default inference steps (default: config's num_inference_steps, else 50)")
    p.add_argument("--scheduler", choices=("ddpm", "ddim"), dest="scheduler_default",
                   help="default sampler for requests (default: config's, else ddpm)")
    return p.parse_args(argv)


def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def export_time():
    # SOURCE_DATE_EPOCH makes the file reproducible byte for byte when wanted.
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    now = (datetime.datetime.fromtimestamp(int(epoch), datetime.timezone.utc) if epoch
           else datetime.datetime.now(datetime.timezone.utc))
    return now.strftime("%Y-%m-%dT%H:%M:%SZ")


def load_decoder(path):
    try:
        agent = safe_load.load_torch_file(path)
    except Exception as e:  # noqa: BLE001 (any load failure is reported the same way)
        raise ExportError(f"{path}: cannot read as a weights-only torch file: {e}") from None
    if not isinstance(agent, dict) or not isinstance(agent.get("decoder"), dict):
        got = sorted(map(str, agent))[:10] if isinstance(agent, dict) else type(agent).__name__
        raise ExportError(f"{path}: expected DiffClone's {{'decoder': state_dict, ...}}, got {got}")
    return agent["decoder"]


def load_stats(path):
    try:
        stats = safe_load.load_tensor_pickle(path)
    except safe_load.UnsafePickleError as e:
        raise ExportError(f"{path}: {e}") from None
    except Exception as e:  # noqa: BLE001
        raise ExportError(f"{path}: cannot unpickle: {e}") from None
    if not isinstance(stats, dict):
        raise ExportError(f"{path}: expected a dict of tensors, got {type(stats).__name__}")
    missing = [k for k in NORMALIZER_KEYS if k not in stats]
    if missing:
        raise ExportError(f"{path}: missing stats {missing}")
    return {k: torch.as_tensor(stats[k]).float().flatten() for k in NORMALIZER_KEYS}


def extract_encoder_state(path):
    """torchvision-named state dict from any of the supported encoder files, plus notes."""
    try:
        obj = safe_load.load_torch_file(path)
    except Exception as e:  # noqa: BLE001
        raise ExportError(f"{path}: cannot read as a weights-only torch file: {e}") from None
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict):
        raise ExportError(f"{path}: expected a state dict, got {type(obj).__name__}")
    notes = []
    q = "module.encoder_q."
    if any(k.startswith(q) for k in obj):
        obj = {k[len(q):]: v for k, v in obj.items() if k.startswith(q) and not k.startswith(q + "fc")}
        notes.append("MoCo checkpoint: using module.encoder_q.* without its fc head")
    elif obj and all(k.startswith("module.") for k in obj):
        obj = {k[len("module."):]: v for k, v in obj.items()}
        notes.append("stripped the DataParallel prefix module.")
    if ("fc.weight" in obj or "fc.bias" in obj) and "fc.0.weight" not in obj:
        obj = {k: v for k, v in obj.items() if k not in ("fc.weight", "fc.bias")}
        notes.append("dropped the classification fc (DiffClone uses fc = Identity)")
    return obj, notes


def split_tensors(sd, what):
    """({key: shape} of tensors, [problem lines for non-tensor values])."""
    bad = [f"{what}: {k} is a {type(v).__name__}, not a tensor" for k, v in sd.items()
           if not isinstance(v, torch.Tensor)]
    return infer.shapes_of(sd), bad


def build(args):
    cfg = run_config.load(args.config) if args.config else {}
    run_config.check_agent_type(cfg)
    hydra_unet = run_config.unet_settings(cfg)
    errors, notes = [], []

    # --- Agent: U-Net + normalizer -------------------------------------------------------
    decoder = load_decoder(args.agent)
    dec_shapes, bad = split_tensors(decoder, args.agent)
    errors += bad
    unet_shapes = {k[len("model."):]: s for k, s in dec_shapes.items() if k.startswith("model.")}
    ucfg = infer.infer_unet_config(unet_shapes, hydra_unet)
    for key, value in hydra_unet.items():
        have = list(ucfg[key]) if key == "down_dims" else ucfg[key]
        want = list(value) if key == "down_dims" else value
        if key != "n_groups" and have != want:
            errors.append(f"{args.config}: unet.{key} is {want}, the checkpoint has {have}")
    try:
        expected = {"model." + k: s for k, s in infer.unet_shapes(ucfg).items()}
    except (ValueError, RuntimeError) as e:
        raise ExportError(f"inferred U-Net {ucfg} cannot be built: {e}") from None

    stats = load_stats(args.stats) if args.stats else None
    norm = {}
    for k in NORMALIZER_KEYS:
        if isinstance(decoder.get(k), torch.Tensor):
            norm[k] = decoder[k].detach().float().flatten()
        elif stats is not None:
            norm[k] = stats[k]
            notes.append(f"{k} taken from {args.stats} (not in the decoder)")

    gcd, input_dim = ucfg["global_cond_dim"], ucfg["input_dim"]
    n_obs = run_config.lookup(cfg, "n_obs_steps")
    if n_obs is None:
        per_step = norm["inp_mean"].numel() if "inp_mean" in norm else gcd
        n_obs = gcd // per_step if per_step and gcd % per_step == 0 else 1
    n_obs = int(n_obs)
    horizon = run_config.lookup(cfg, "H")
    if horizon is None:
        horizon = norm["out_mean"].numel() // input_dim if "out_mean" in norm else 16
    horizon = int(horizon)
    if n_obs < 1 or gcd % n_obs:
        raise ExportError(f"global_cond_dim {gcd} is not a multiple of n_obs_steps {n_obs}")
    obs_dim = gcd // n_obs
    norm_expected = {"inp_mean": (obs_dim,), "inp_std": (obs_dim,),
                     "out_mean": (horizon * input_dim,), "out_std": (horizon * input_dim,)}
    # A stat is expected in the decoder unless it was missing there and --stats supplied it.
    expected.update({k: s for k, s in norm_expected.items() if k in decoder or k not in norm})
    missing, unexpected, misshaped = infer.compare(expected, dec_shapes)
    for k, s in norm_expected.items():  # stats taken from --stats are checked too
        if k not in decoder and k in norm and tuple(norm[k].shape) != s:
            misshaped.append((f"{k} (from {args.stats})", s, tuple(norm[k].shape)))
    desc = ", ".join(f"{k}={ucfg[k]}" for k in UNET_ORDER)
    listing = infer.format_problems(
        f"{args.agent}: decoder does not match ConditionalUnet1D({desc}), horizon {horizon}, "
        f"n_obs_steps {n_obs}", missing, unexpected, misshaped)
    if listing:
        errors.append(listing)

    # --- Encoder -------------------------------------------------------------------------
    if args.encoder == "none":
        arch, head, enc_sd = "none", "none", {}
        emb_dim = args.embedding_dim or 2048
    else:
        enc_sd, enc_notes = extract_encoder_state(args.encoder)
        notes += [f"{args.encoder}: {n}" for n in enc_notes]
        enc_shapes, bad = split_tensors(enc_sd, args.encoder)
        errors += bad
        arch, head = infer.infer_encoder_arch(enc_shapes)
        emb_dim = encoders.output_dim(arch)
        exp_enc = infer.encoder_shapes(arch, head)
        listing = infer.format_problems(
            f"{args.encoder}: does not match torchvision {arch} (head {head})",
            *infer.compare(exp_enc, enc_shapes, optional=("num_batches_tracked",)))
        if listing:
            errors.append(listing)
        enc_sd = {k: enc_sd[k] for k in exp_enc if k in enc_sd}  # reference order

    if errors:
        raise ExportError("\n".join(errors))

    # --- Consistency of the pieces -------------------------------------------------------
    joint_dim = obs_dim - emb_dim
    if joint_dim <= 0:
        errors.append(f"observation size {obs_dim} (global_cond_dim {gcd} / n_obs_steps {n_obs}) "
                      f"leaves no room for joints next to the {emb_dim}-d embedding of {arch}")
    factor = 2 ** (len(ucfg["down_dims"]) - 1)
    if horizon % factor:
        errors.append(f"horizon {horizon} is not divisible by {factor} (U-Net downsampling)")
    in_dim, out_dim = run_config.lookup(cfg, "in_dim"), run_config.lookup(cfg, "out_dim")
    if in_dim is not None and int(in_dim) != obs_dim:
        errors.append(f"{args.config}: in_dim {in_dim}, but the checkpoint's observation has {obs_dim}")
    if out_dim is not None and int(out_dim) not in (input_dim, horizon * input_dim):
        errors.append(f"{args.config}: out_dim {out_dim}, expected {input_dim} or {horizon * input_dim}")
    for k in ("inp_std", "out_std"):
        v = norm[k]
        if not torch.all(torch.isfinite(v)) or not torch.all(v > 0):
            errors.append(f"{k}: every std must be finite and > 0 (min {v.min().item()})")
    if stats is not None:
        for k in NORMALIZER_KEYS:
            if k in decoder and tuple(stats[k].shape) != tuple(norm[k].shape):
                errors.append(f"{args.stats}: {k} has shape {list(stats[k].shape)}, "
                              f"the decoder {list(norm[k].shape)}")
            elif k in decoder and not torch.allclose(stats[k], norm[k], rtol=1e-6, atol=1e-7):
                diff = (stats[k] - norm[k]).abs().max().item()
                errors.append(f"{args.stats}: {k} disagrees with the decoder's (max |diff| {diff:g})")
    execute = (args.execute_steps if args.execute_steps is not None
               else run_config.lookup(cfg, "execute_steps", 8))
    if not 1 <= int(execute) <= horizon:
        errors.append(f"execute_steps {execute} must be in [1, horizon {horizon}]")

    sched = run_config.scheduler_settings(cfg)
    if args.scheduler_steps is not None:
        sched["num_inference_steps"] = args.scheduler_steps
    if args.scheduler_default is not None:
        sched["default"] = args.scheduler_default
    try:
        for kind in ("ddpm", "ddim"):
            schedulers.make_scheduler(sched, kind).set_timesteps(sched["num_inference_steps"])
    except ValueError as e:
        errors.append(f"scheduler: {e}")
    if errors:
        raise ExportError("\n".join(errors))

    # --- Tensors -------------------------------------------------------------------------
    def dtype_for(array):
        return args.dtype if np.ndim(array) >= 2 else "f32"

    tensors = []
    for name, array in encoders.fold_state_dict(enc_sd).items():
        tensors.append(("encoder." + name, array, dtype_for(array)))
    for key in expected:
        if key.startswith("model."):
            array = decoder[key].detach().float().numpy()
            tensors.append(("unet." + key[len("model."):], array, dtype_for(array)))
    for k in NORMALIZER_KEYS:
        tensors.append(("normalizer." + k, norm[k].numpy(), "f32"))

    sources = [("agent", args.agent), ("stats", args.stats), ("config", args.config),
               ("encoder", None if args.encoder == "none" else args.encoder)]
    meta = {
        "format": "diffclone-weights",
        "task": args.task,
        "name": args.name or args.task,
        "version": args.version,
        "provenance": {
            "exporter": EXPORTER, "export_time": export_time(), "dtype": args.dtype,
            "sources": [{"role": r, "path": p, "sha256": sha256(p)} for r, p in sources if p],
        },
        "layout": {"joint_dim": joint_dim, "embedding_dim": emb_dim, "horizon": horizon,
                   "action_dim": input_dim, "execute_steps": int(execute),
                   "image_size": encoders.CROP, "n_obs_steps": n_obs},
        "encoder": {"arch": arch, "head": head, "output_dim": emb_dim,
                    "resize": encoders.RESIZE, "crop": encoders.CROP,
                    "mean": encoders.IMAGENET_MEAN, "std": encoders.IMAGENET_STD},
        "unet": {k: (list(ucfg[k]) if k == "down_dims" else ucfg[k]) for k in UNET_ORDER},
        "normalizer": {"type": "mean_std"},
        "scheduler": sched,
    }
    return meta, tensors, notes


def main(argv=None):
    args = parse_args(argv)
    try:
        meta, tensors, notes = build(args)
        tmp = f"{args.out}.tmp{os.getpid()}"
        try:
            weights_format.write(tmp, meta, tensors)
            os.replace(tmp, args.out)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
    except (ExportError, run_config.RunConfigError, weights_format.WeightsFormatError) as e:
        print(f"export.py: error: {e}", file=sys.stderr)
        return 1
    for n in notes:
        print(f"export.py: note: {n}", file=sys.stderr)
    n_params = sum(int(np.prod(np.shape(a))) for _, a, _ in tensors)
    print(f"export.py: wrote {args.out}: {len(tensors)} tensors, {n_params} values, "
          f"{os.path.getsize(args.out)} bytes, encoder {meta['encoder']['arch']} "
          f"({meta['encoder']['head']}), dtype {args.dtype}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
