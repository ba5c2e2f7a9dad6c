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
from diffclone_ref import checkpoints, encoders, infer, run_config, schedulers  # noqa: E402

NORMALIZER_KEYS = checkpoints.NORMALIZER_KEYS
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


def non_tensors(sd, what):
    return [f"{what}: {k} is a {type(v).__name__}, not a tensor" for k, v in sd.items()
            if not isinstance(v, torch.Tensor)]


class Agent:
    """The checked contents of Agent.pth (+ stats): U-Net config and weights, normalizer."""

    def __init__(self, args, cfg, errors, notes):
        hydra_unet = run_config.unet_settings(cfg)
        self.decoder = checkpoints.load_decoder(args.agent)
        errors += non_tensors(self.decoder, args.agent)
        shapes = infer.shapes_of(self.decoder)
        unet_shapes = {k[len("model."):]: s for k, s in shapes.items() if k.startswith("model.")}
        # Shapes decide; the config fills in what they cannot tell (n_groups) and must agree.
        self.ucfg = ucfg = infer.infer_unet_config(unet_shapes, hydra_unet)
        for key, want in hydra_unet.items():
            have = ucfg[key]
            if key != "n_groups" and (list(have) if key == "down_dims" else have) != \
                    (list(want) if key == "down_dims" else want):
                errors.append(f"{args.config}: unet.{key} is {want}, the checkpoint has {have}")
        try:
            self.expected = {"model." + k: s for k, s in infer.unet_shapes(ucfg).items()}
        except (ValueError, RuntimeError) as e:
            raise ExportError(f"inferred U-Net {ucfg} cannot be built: {e}") from None

        self.stats = checkpoints.load_stats(args.stats) if args.stats else None
        self.norm = {}
        for k in NORMALIZER_KEYS:
            if isinstance(self.decoder.get(k), torch.Tensor):
                self.norm[k] = self.decoder[k].detach().float().flatten()
            elif self.stats is not None:
                self.norm[k] = self.stats[k]
                notes.append(f"{k} taken from {args.stats} (not in the decoder)")

        gcd, input_dim = ucfg["global_cond_dim"], ucfg["input_dim"]
        n_obs = run_config.lookup(cfg, "n_obs_steps")
        if n_obs is None:  # inp_mean holds one step's stats
            per_step = self.norm["inp_mean"].numel() if "inp_mean" in self.norm else gcd
            n_obs = gcd // per_step if per_step and gcd % per_step == 0 else 1
        horizon = run_config.lookup(cfg, "H")
        if horizon is None:  # out_mean holds horizon * action_dim values
            horizon = self.norm["out_mean"].numel() // input_dim if "out_mean" in self.norm else 16
        self.n_obs, self.horizon = int(n_obs), int(horizon)
        if self.n_obs < 1 or gcd % self.n_obs:
            raise ExportError(f"global_cond_dim {gcd} is not a multiple of n_obs_steps {n_obs}")
        self.obs_dim = gcd // self.n_obs

        norm_shapes = {"inp_mean": (self.obs_dim,), "inp_std": (self.obs_dim,),
                       "out_mean": (self.horizon * input_dim,), "out_std": (self.horizon * input_dim,)}
        # A stat is expected in the decoder unless it was missing there and --stats supplied it.
        for k, s in norm_shapes.items():
            if k in self.decoder or k not in self.norm:
                self.expected[k] = s
        missing, unexpected, misshaped = infer.compare(self.expected, shapes)
        for k, s in norm_shapes.items():
            if k not in self.decoder and k in self.norm and tuple(self.norm[k].shape) != s:
                misshaped.append((f"{k} (from {args.stats})", s, tuple(self.norm[k].shape)))
        desc = ", ".join(f"{k}={ucfg[k]}" for k in UNET_ORDER)
        listing = infer.format_problems(
            f"{args.agent}: decoder does not match ConditionalUnet1D({desc}), horizon "
            f"{self.horizon}, n_obs_steps {self.n_obs}", missing, unexpected, misshaped)
        if listing:
            errors.append(listing)

    def check_values(self, args, errors):
        for k in ("inp_std", "out_std"):
            v = self.norm[k]
            if not torch.all(torch.isfinite(v)) or not torch.all(v > 0):
                errors.append(f"{k}: every std must be finite and > 0 (min {v.min().item()})")
        if self.stats is None:
            return
        for k in NORMALIZER_KEYS:
            if k not in self.decoder:
                continue
            if tuple(self.stats[k].shape) != tuple(self.norm[k].shape):
                errors.append(f"{args.stats}: {k} has shape {list(self.stats[k].shape)}, "
                              f"the decoder {list(self.norm[k].shape)}")
            elif not torch.allclose(self.stats[k], self.norm[k], rtol=1e-6, atol=1e-7):
                diff = (self.stats[k] - self.norm[k]).abs().max().item()
                errors.append(f"{args.stats}: {k} disagrees with the decoder's (max |diff| {diff:g})")


class Encoder:
    """The checked visual encoder: arch, head, embedding size, torchvision state dict."""

    def __init__(self, args, errors, notes):
        if args.encoder == "none":
            self.arch, self.head, self.state = "none", "none", {}
            self.dim = args.embedding_dim or 2048
            return
        sd, enc_notes = checkpoints.load_encoder_state(args.encoder)
        notes += [f"{args.encoder}: {n}" for n in enc_notes]
        errors += non_tensors(sd, args.encoder)
        shapes = infer.shapes_of(sd)
        self.arch, self.head = infer.infer_encoder_arch(shapes)
        self.dim = encoders.output_dim(self.arch)
        expected = infer.encoder_shapes(self.arch, self.head)
        listing = infer.format_problems(
            f"{args.encoder}: does not match torchvision {self.arch} (head {self.head})",
            *infer.compare(expected, shapes, optional=("num_batches_tracked",)))
        if listing:
            errors.append(listing)
        self.state = {k: sd[k] for k in expected if k in sd}  # reference order

    def folded(self):
        return encoders.fold_state_dict(self.state)


def scheduler_config(args, cfg, errors):
    sched = run_config.scheduler_settings(cfg)
    if args.scheduler_steps is not None:
        sched["num_inference_steps"] = args.scheduler_steps
    if args.scheduler_default is not None:
        sched["default"] = args.scheduler_default
    try:  # both samplers must accept the settings, whichever a request picks
        for kind in ("ddpm", "ddim"):
            schedulers.make_scheduler(sched, kind).set_timesteps(sched["num_inference_steps"])
    except ValueError as e:
        errors.append(f"scheduler: {e}")
    return sched


def build(args):
    """-> (metadata, [(name, array, dtype)], notes); raises ExportError listing every problem."""
    cfg = run_config.load(args.config) if args.config else {}
    run_config.check_agent_type(cfg)
    errors, notes = [], []
    agent = Agent(args, cfg, errors, notes)
    enc = Encoder(args, errors, notes)
    if errors:
        raise ExportError("\n".join(errors))

    ucfg, horizon = agent.ucfg, agent.horizon
    joint_dim = agent.obs_dim - enc.dim
    if joint_dim <= 0:
        errors.append(f"observation size {agent.obs_dim} (global_cond_dim / n_obs_steps) leaves "
                      f"no room for joints next to the {enc.dim}-d embedding of {enc.arch}")
    factor = 2 ** (len(ucfg["down_dims"]) - 1)
    if horizon % factor:
        errors.append(f"horizon {horizon} is not divisible by {factor} (U-Net downsampling)")
    in_dim, out_dim = run_config.lookup(cfg, "in_dim"), run_config.lookup(cfg, "out_dim")
    if in_dim is not None and int(in_dim) != agent.obs_dim:
        errors.append(f"{args.config}: in_dim {in_dim}, the checkpoint's observation has {agent.obs_dim}")
    action_dim = ucfg["input_dim"]
    if out_dim is not None and int(out_dim) not in (action_dim, horizon * action_dim):
        errors.append(f"{args.config}: out_dim {out_dim}, expected {action_dim} or {horizon * action_dim}")
    agent.check_values(args, errors)
    execute = (args.execute_steps if args.execute_steps is not None
               else run_config.lookup(cfg, "execute_steps", 8))
    if not 1 <= int(execute) <= horizon:
        errors.append(f"execute_steps {execute} must be in [1, horizon {horizon}]")
    sched = scheduler_config(args, cfg, errors)
    if errors:
        raise ExportError("\n".join(errors))

    def dtype_for(array):  # weights of rank >= 2 take --dtype; biases, GroupNorm stay f32
        return args.dtype if np.ndim(array) >= 2 else "f32"

    tensors = [("encoder." + n, a, dtype_for(a)) for n, a in enc.folded().items()]
    for key in agent.expected:
        if key.startswith("model."):
            array = agent.decoder[key].detach().float().numpy()
            tensors.append(("unet." + key[len("model."):], array, dtype_for(array)))
    tensors += [("normalizer." + k, agent.norm[k].numpy(), "f32") for k in NORMALIZER_KEYS]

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
        "layout": {"joint_dim": joint_dim, "embedding_dim": enc.dim, "horizon": horizon,
                   "action_dim": action_dim, "execute_steps": int(execute),
                   "image_size": encoders.CROP, "n_obs_steps": agent.n_obs},
        "encoder": {"arch": enc.arch, "head": enc.head, "output_dim": enc.dim,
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
    except (ExportError, checkpoints.CheckpointError, run_config.RunConfigError,
            weights_format.WeightsFormatError, OSError) as e:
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
