#!/usr/bin/env python3
"""Converts DiffClone's checkpoint files into one `.bin` weights file (docs/weights-format.md):
a diffusion policy (--agent), or one of the paper's baselines (--bc, --vinn; docs/baselines.md).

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
import encoder_int8  # noqa: E402
import weights_format  # noqa: E402
from diffclone_ref import baselines, checkpoints, encoders, infer, run_config, schedulers  # noqa: E402
from diffclone_ref import pipeline, unet  # noqa: E402

NORMALIZER_KEYS = checkpoints.NORMALIZER_KEYS
EXPORTER = "model/python/export.py"
UNET_ORDER = ("input_dim", "global_cond_dim", "diffusion_step_embed_dim", "down_dims",
              "kernel_size", "n_groups", "cond_predict_scale")

EPILOG = """\
policies: one of --agent (DiffClone's diffusion policy), --bc or --vinn (the baselines,
docs/baselines.md); each goes with --encoder, the visual encoder it was trained on.

inputs:
  --agent     DiffClone's Agent.pth (torch zip): {'epoch', 'optimizer', 'decoder': state_dict};
              the decoder holds inp_mean, inp_std, out_mean, out_std and model.<U-Net keys>.
              An 'ema' dict of the same model.<U-Net keys> (train_diffclone.py --ema-power),
              when present, is exported instead of the decoder's weights (--weights raw: not).
              U-Net input_dim, global_cond_dim, diffusion_step_embed_dim, down_dims,
              kernel_size and cond_predict_scale are inferred from its shapes; horizon from
              out_mean (horizon * input_dim values); n_obs_steps from global_cond_dim / inp_mean.
  --stats     policy_stats.pkl: a plain pickle of torch tensors {inp_mean, inp_std, out_mean,
              out_std}; must agree with the decoder's (it fills in stats the decoder lacks).
  --encoder   MoCo checkpoint {'state_dict': {'module.encoder_q.*'}} (fc head dropped), a plain
              torchvision ResNet state dict (a 1000-way fc is dropped), Deltas_Forced_MOCO
              (torchvision keys plus fc.0.*, fc.2.*: the deltas_mlp head), or the state dict of
              diffclone_ref.encoders.ResNetSpatialSoftmax (torchvision keys plus
              spatial_softmax.keypoints.{weight,bias}, spatial_softmax.temperature: the
              spatial_softmax head, 2K outputs; the temperature is folded into the keypoint
              conv). resnet18/34/50 is inferred from the blocks, the base width (64 for
              torchvision's own) from conv1.weight's output channels. BatchNorm is folded into
              the convolutions (float64).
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
                  actions: absolute      # or relative: targets minus the observed joints;
                                         # or increments: row 0 the target, later rows steps;
                                         # or dct: the rows' DCT-II coefficients
                                         # or dct_relative: those of the targets minus
                                         # the observed joints
                                         # (layout.actions in the file; the server undoes it)
                  unet: {down_dims: [256, 512, 1024], diffusion_step_embed_dim: 256,
                         kernel_size: 5, n_groups: 8, cond_predict_scale: true}
                scheduler:               # diffusers 0.21.4 fields + default, num_inference_steps, eta
                  num_train_timesteps: 100
                  beta_schedule: squaredcos_cap_v2
              n_groups cannot be seen in the shapes: it comes from the config, else 8.
              Scheduler default (DiffClone's): DDPM, 100 train steps, squaredcos_cap_v2,
              clip_sample true, epsilon, leading spacing, 50 inference steps.

  --bc        train_bc.py's bc.pth (torch zip, read weights-only): {'kind': 'bc_mlp',
              'hidden_dims', 'joint_dim', 'embedding_dim', 'horizon', 'action_dim',
              'execute_steps', 'model': {layers.<i>.weight, layers.<i>.bias}, 'stats':
              {inp_mean, inp_std, out_mean, out_std}}. Every tensor is checked against the MLP
              those fields describe. Written as policy.kind bc_mlp: bc_mlp.layers.<i>.* and
              normalizer.*, no U-Net or scheduler.
  --vinn      build_vinn.py's vinn.pth (torch zip, read weights-only): {'kind': 'vinn', 'k',
              'joint_dim', 'embedding_dim', 'horizon', 'action_dim', 'execute_steps',
              'keys': [N, E], 'values': [N, horizon * action_dim]}. Written as policy.kind vinn:
              vinn.keys, vinn.values (always f32), no normalizer. --k overrides k.
  With --bc and --vinn the checkpoint's embedding_dim must be the encoder's output size
  (with --encoder none it is the default --embedding-dim); --stats, --config, --scheduler and
  --scheduler-steps belong to --agent and are refused.

--dtype f16|bf16 stores weights of rank >= 2 in that type; biases, GroupNorm parameters and the
normalizer stay f32 (and VINN's keys and values). --dtype int8 (--agent only) stores the U-Net's
convolution and linear weights as symmetric int8 with one f32 scale per output channel
(max |w| / 127; axis 1 of a transposed convolution's [in, out, k]) but the outermost level's
(--int8-keep auto: f16), and the encoder's in bf16;
with --calibration the encoder's convolutions but the stem go int8 the same way, each with the
largest value it stores over the calibration images as encoder.<conv>.output_max (the static
range of the C++ encoder's u8 activations; model/python/encoder_int8.py). Exit status: 0 on success, 1 on any mismatch or invalid input (all
problems are listed on stderr), 2 on bad command-line arguments.
"""


class ExportError(Exception):
    pass


def parse_args(argv):
    p = argparse.ArgumentParser(
        prog="export.py", description="Export DiffClone checkpoints to a .bin weights file.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    policy = p.add_mutually_exclusive_group(required=True)
    policy.add_argument("--agent", metavar="Agent.pth", help="DiffClone agent checkpoint")
    policy.add_argument("--bc", metavar="bc.pth",
                        help="BC baseline checkpoint (model/python/train/train_bc.py)")
    policy.add_argument("--vinn", metavar="vinn.pth",
                        help="VINN baseline checkpoint (model/python/train/build_vinn.py)")
    p.add_argument("--k", type=int, metavar="K",
                   help="with --vinn: neighbours averaged (default: the checkpoint's k)")
    p.add_argument("--stats", metavar="policy_stats.pkl", help="normalizer stats pickle (checked)")
    p.add_argument("--config", metavar="hydra.yaml", help="run config (format below)")
    p.add_argument("--encoder", required=True, metavar="ENC",
                   help="visual encoder checkpoint, or 'none'")
    p.add_argument("--embedding-dim", type=int, metavar="N",
                   help="with --encoder none: the embedding size (default 2048)")
    p.add_argument("--out", required=True, metavar="OUT.bin", help="weights file to write")
    p.add_argument("--dtype", choices=("f32", "f16", "bf16", "int8"), default="f32",
                   help="storage type of weight matrices/kernels (default f32: exact parity; "
                   "int8: the U-Net's in int8 per output channel, the encoder's in bf16, or "
                   "in int8 too with --calibration)")
    p.add_argument("--calibration", nargs="+", metavar="IMAGES",
                   help="with --dtype int8: camera frames of the task (files or directories of "
                   ".jpg/.png, e.g. a recorded expert run): the encoder's convolutions go int8 "
                   "too, with activation ranges calibrated on them")
    p.add_argument("--calibration-count", dest="calibration_count", type=int, default=64,
                   metavar="N", help="with --calibration: use at most N of the images, evenly "
                   "spaced over the sorted set (default 64)")
    p.add_argument("--int8-keep", dest="int8_keep", default="auto", metavar="PREFIXES",
                   help="with --dtype int8: the U-Net layers whose weights stay f16: 'auto' "
                   "(default) the outermost level, at full temporal resolution (down_modules.0, "
                   "the last up module, final_conv); 'none'; or comma-separated tensor-name "
                   "prefixes without 'unet.', e.g. final_conv")
    p.add_argument("--resize", type=int, default=encoders.RESIZE, metavar="N",
                   help=f"encoder input: Resize(N) of the short side (default {encoders.RESIZE})")
    p.add_argument("--crop", type=int, default=encoders.CROP, metavar="N",
                   help=f"encoder input: CenterCrop(N) after the resize (default {encoders.CROP})")
    p.add_argument("--task", default="pour", help="task name in the metadata (default pour)")
    p.add_argument("--name", help="model name in the metadata (default: the task)")
    p.add_argument("--version", default="1", help="model version string (default 1)")
    p.add_argument("--execute_steps", "--execute-steps", type=int, dest="execute_steps",
                   help="actions executed per chunk (default: config's execute_steps, else 8)")
    p.add_argument("--scheduler-steps", "--scheduler_steps", type=int, dest="scheduler_steps",
                   help="default inference steps (default: config's num_inference_steps, else 50)")
    p.add_argument("--weights", choices=("ema", "raw"), default="ema",
                   help="with an Agent.pth that holds an EMA of the weights ('ema', from "
                   "train_diffclone.py --ema-power): export the EMA (default) or the raw weights")
    p.add_argument("--scheduler", choices=("ddpm", "ddim"), dest="scheduler_default",
                   help="default sampler for requests (default: config's, else ddpm)")
    args = p.parse_args(argv)
    if args.agent is None:
        given = [f for f, v in (("--stats", args.stats), ("--config", args.config),
                                ("--scheduler", args.scheduler_default),
                                ("--scheduler-steps", args.scheduler_steps),
                                ("--dtype int8", args.dtype == "int8" or None)) if v is not None]
        if given:
            p.error(f"{', '.join(given)}: only for --agent (a diffusion policy); "
                    f"{'--bc' if args.bc else '--vinn'} has no scheduler or separate stats")
    if args.calibration and args.dtype != "int8":
        p.error("--calibration: only with --dtype int8")
    if args.calibration and args.encoder == "none":
        p.error("--calibration: there is no encoder to calibrate (--encoder none)")
    if args.calibration_count < 1:
        p.error(f"--calibration-count {args.calibration_count} must be >= 1")
    if args.k is not None and args.vinn is None:
        p.error("--k: only for --vinn")
    return args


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
        ema, updates = checkpoints.load_ema(args.agent)
        if ema is not None and args.weights == "ema":
            raw = sorted(k for k in self.decoder if k.startswith("model."))
            if sorted(ema) != raw:
                errors.append(f"{args.agent}: 'ema' holds {len(ema)} tensors, not the decoder's "
                              f"{len(raw)} model.* keys (first differing: "
                              f"{sorted(set(ema) ^ set(raw))[:3]})")
            else:
                self.decoder = {**self.decoder, **ema}
                notes.append(f"exported the EMA of the weights ({updates} updates; --weights "
                             f"raw for the raw ones)")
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
    """The checked visual encoder: arch, width, head, embedding size, torchvision state dict."""

    def __init__(self, args, errors, notes):
        self.width, self.num_keypoints = 64, None
        if args.encoder == "none":
            self.arch, self.head, self.state = "none", "none", {}
            self.dim = args.embedding_dim or 2048
            return
        sd, enc_notes = checkpoints.load_encoder_state(args.encoder)
        notes += [f"{args.encoder}: {n}" for n in enc_notes]
        errors += non_tensors(sd, args.encoder)
        shapes = infer.shapes_of(sd)
        cfg = infer.infer_encoder(shapes)
        self.arch, self.head = cfg["arch"], cfg["head"]
        self.width, self.num_keypoints = cfg["width"], cfg["num_keypoints"]
        conv1 = shapes.get("conv1.weight")
        if conv1 is not None and len(conv1) == 4 and not 1 <= conv1[0] <= encoders.MAX_WIDTH:
            errors.append(f"{args.encoder}: conv1.weight has shape {list(conv1)}: the encoder "
                          f"width (its output channels) must be in [1, {encoders.MAX_WIDTH}]")
            self.state, self.dim = {}, 0
            return
        self.dim = encoders.output_dim(self.arch, self.width, self.head, self.num_keypoints)
        expected = infer.encoder_shapes(self.arch, self.head, self.width, self.num_keypoints)
        what = f"torchvision {self.arch}" + (f" of width {self.width}" if self.width != 64 else "")
        if self.head == "spatial_softmax":
            what += f" (head spatial_softmax, {self.num_keypoints} keypoints)"
        else:
            what += f" (head {self.head})"
        listing = infer.format_problems(
            f"{args.encoder}: does not match {what}",
            *infer.compare(expected, shapes, optional=("num_batches_tracked",)))
        if listing:
            errors.append(listing)
        self.state = {k: sd[k] for k in expected if k in sd}  # reference order
        t = self.state.get("spatial_softmax.temperature")
        if t is not None and t.numel() == 1 and not (torch.isfinite(t).all() and t.item() != 0):
            errors.append(f"{args.encoder}: spatial_softmax.temperature is {t.item()}: it must "
                          f"be finite and non-zero (the keypoint logits are divided by it)")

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


def _int_field(ck, key, path, errors, lo=1, hi=1 << 16, default=None):
    v = ck.get(key, default)
    if isinstance(v, torch.Tensor) and v.numel() == 1 and not v.is_floating_point():
        v = int(v.item())
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        errors.append(f"{path}: '{key}' is {v!r}, expected an integer in [{lo}, {hi}]")
        return None
    return v


class Baseline:
    """The checked contents of bc.pth or vinn.pth (diffclone_ref.baselines)."""

    def __init__(self, args, errors, notes):
        self.path = args.bc or args.vinn
        self.kind = baselines.BC_KIND if args.bc else baselines.VINN_KIND
        ck = checkpoints.load_baseline(self.path, self.kind)
        self.joint_dim = _int_field(ck, "joint_dim", self.path, errors, hi=1024)
        self.embedding_dim = _int_field(ck, "embedding_dim", self.path, errors, lo=0, hi=1 << 24)
        self.horizon = _int_field(ck, "horizon", self.path, errors, hi=4096)
        self.action_dim = _int_field(ck, "action_dim", self.path, errors, hi=1024)
        self.execute_steps = _int_field(ck, "execute_steps", self.path, errors, hi=4096, default=8)
        if None in (self.joint_dim, self.embedding_dim, self.horizon, self.action_dim):
            raise ExportError("\n".join(errors))
        self.obs_dim = self.joint_dim + self.embedding_dim
        self.chunk = self.horizon * self.action_dim
        self.tensors = []  # (name, float32 array, "weight" | "f32")
        if self.kind == baselines.BC_KIND:
            self._bc(ck, errors)
        else:
            self._vinn(ck, args, errors, notes)

    def _bc(self, ck, errors):
        hidden = ck.get("hidden_dims")
        if (not isinstance(hidden, (list, tuple)) or len(hidden) > baselines.MAX_HIDDEN_LAYERS
                or not all(isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= 1 << 16
                           for h in hidden)):
            raise ExportError(f"{self.path}: 'hidden_dims' is {hidden!r}, expected a list of at "
                              f"most {baselines.MAX_HIDDEN_LAYERS} integers in [1, 65536]")
        self.hidden_dims = [int(h) for h in hidden]
        model, stats = ck.get("model"), ck.get("stats")
        for key, v in (("model", model), ("stats", stats)):
            if not isinstance(v, dict):
                raise ExportError(f"{self.path}: '{key}' is a {type(v).__name__}, not a dict of "
                                  f"tensors")
        errors += non_tensors(model, f"{self.path} model")
        errors += non_tensors(stats, f"{self.path} stats")
        expected = baselines.bc_shapes(self.obs_dim, self.chunk, self.hidden_dims)
        listing = infer.format_problems(
            f"{self.path}: model does not match the MLP {self.obs_dim} -> "
            f"{' -> '.join(map(str, self.hidden_dims + [self.chunk]))} (joint_dim "
            f"{self.joint_dim} + embedding_dim {self.embedding_dim} in, horizon {self.horizon} "
            f"x action_dim {self.action_dim} out)", *infer.compare(expected, infer.shapes_of(model)))
        stat_shapes = {"inp_mean": (self.obs_dim,), "inp_std": (self.obs_dim,),
                       "out_mean": (self.chunk,), "out_std": (self.chunk,)}
        stat_listing = infer.format_problems(
            f"{self.path}: stats do not match the layout", *infer.compare(
                stat_shapes, {k: tuple(v.flatten().shape) for k, v in stats.items()
                              if isinstance(v, torch.Tensor)}))
        errors += [x for x in (listing, stat_listing) if x]
        if listing or stat_listing:
            return
        for key in ("inp_std", "out_std"):
            v = stats[key].float()
            if not torch.all(torch.isfinite(v)) or not torch.all(v > 0):
                errors.append(f"{self.path}: stats {key}: every std must be finite and > 0 "
                              f"(min {v.min().item()})")
        for key in expected:
            self.tensors.append((f"bc_mlp.{key}", model[key].detach().float().numpy(),
                                 "weight" if key.endswith(".weight") else "f32"))
        for key in baselines.STATS_KEYS:
            self.tensors.append((f"normalizer.{key}", stats[key].detach().float().flatten().numpy(),
                                 "f32"))

    def _vinn(self, ck, args, errors, notes):
        keys, values = ck.get("keys"), ck.get("values")
        for key, v in (("keys", keys), ("values", values)):
            if not isinstance(v, torch.Tensor):
                raise ExportError(f"{self.path}: '{key}' is a {type(v).__name__}, not a tensor")
        n = keys.shape[0] if keys.dim() == 2 else None
        if keys.dim() != 2 or keys.shape[1] != self.embedding_dim:
            errors.append(f"{self.path}: keys has shape {list(keys.shape)}, expected "
                          f"[N, embedding_dim {self.embedding_dim}]")
        if values.dim() != 2 or values.shape[1] != self.chunk or values.shape[0] != n:
            errors.append(f"{self.path}: values has shape {list(values.shape)}, expected "
                          f"[N {n}, horizon {self.horizon} x action_dim {self.action_dim} = "
                          f"{self.chunk}]")
        if errors:
            return
        if not 1 <= n <= baselines.MAX_VINN_KEYS:
            errors.append(f"{self.path}: {n} keys, expected 1 to {baselines.MAX_VINN_KEYS}")
        k = args.k if args.k is not None else ck.get("k", 5)
        if args.k is not None and args.k != ck.get("k"):
            notes.append(f"k = {args.k} (--k), the checkpoint has {ck.get('k')}")
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= min(n, baselines.MAX_VINN_K):
            errors.append(f"k is {k!r}, expected an integer in [1, {min(n, baselines.MAX_VINN_K)}] "
                          f"(the number of keys, at most {baselines.MAX_VINN_K})")
        self.k, self.num_keys = k, n
        for key, v in (("keys", keys), ("values", values)):
            v = v.detach().float()
            if not torch.all(torch.isfinite(v)):
                errors.append(f"{self.path}: {key} has non-finite values")
            self.tensors.append((f"vinn.{key}", v.numpy(), "f32"))
        if args.dtype != "f32":
            notes.append(f"vinn.keys and vinn.values stay f32 (--dtype {args.dtype} applies to "
                         f"the encoder only)")

    def policy_meta(self):
        if self.kind == baselines.BC_KIND:
            return {"kind": self.kind, "hidden_dims": self.hidden_dims}
        return {"kind": self.kind, "k": self.k, "num_keys": self.num_keys}


def common_meta(args, sources, layout, enc, dtype):
    """The metadata every policy kind has: names, provenance, layout, encoder."""
    return {
        "format": "diffclone-weights",
        "task": args.task,
        "name": args.name or args.task,
        "version": args.version,
        "provenance": {
            "exporter": EXPORTER, "export_time": export_time(), "dtype": dtype,
            "sources": [{"role": r, "path": p, "sha256": sha256(p)} for r, p in sources if p],
        },
        "layout": layout,
        "encoder": {"arch": enc.arch, "width": enc.width, "head": enc.head,
                    "output_dim": enc.dim, "resize": args.resize, "crop": args.crop,
                    "mean": encoders.IMAGENET_MEAN, "std": encoders.IMAGENET_STD},
    }


def build_baseline(args):
    """--bc / --vinn -> (metadata, tensors, notes), as build()."""
    errors, notes = [], []
    base = Baseline(args, errors, notes)
    if args.encoder == "none" and args.embedding_dim is None:
        args.embedding_dim = base.embedding_dim
    enc = Encoder(args, errors, notes)
    if errors:
        raise ExportError("\n".join(errors))
    if enc.dim != base.embedding_dim:
        errors.append(f"{base.path}: trained on {base.embedding_dim}-d embeddings, but the "
                      f"encoder ({enc.arch}, head {enc.head}) gives {enc.dim}")
    execute = args.execute_steps if args.execute_steps is not None else base.execute_steps
    if not 1 <= int(execute) <= base.horizon:
        errors.append(f"execute_steps {execute} must be in [1, horizon {base.horizon}]")
    if not 1 <= args.crop <= args.resize:
        errors.append(f"--crop {args.crop} must be in [1, --resize {args.resize}]")
    if errors:
        raise ExportError("\n".join(errors))

    def dtype_for(array):
        return args.dtype if np.ndim(array) >= 2 else "f32"

    tensors = [("encoder." + n, a, dtype_for(a)) for n, a in enc.folded().items()]
    tensors += [(n, a, dtype_for(a) if d == "weight" else "f32") for n, a, d in base.tensors]
    layout = {"joint_dim": base.joint_dim, "embedding_dim": enc.dim, "horizon": base.horizon,
              "action_dim": base.action_dim, "execute_steps": int(execute),
              "image_size": args.crop, "n_obs_steps": 1}
    sources = [(base.kind, base.path), ("encoder", None if args.encoder == "none" else args.encoder)]
    meta = common_meta(args, sources, layout, enc, args.dtype)
    meta["policy"] = base.policy_meta()
    if base.kind == baselines.BC_KIND:
        meta["normalizer"] = {"type": "mean_std"}
    return meta, tensors, notes


def build(args):
    """-> (metadata, [(name, array, dtype)], notes); raises ExportError listing every problem."""
    if args.agent is None:
        return build_baseline(args)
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
    if not 1 <= args.crop <= args.resize:
        errors.append(f"--crop {args.crop} must be in [1, --resize {args.resize}]")
    if errors:
        raise ExportError("\n".join(errors))

    def dtype_for(array):  # weights of rank >= 2 take --dtype; biases, GroupNorm stay f32
        if np.ndim(array) < 2:
            return "f32"
        return "bf16" if args.dtype == "int8" else args.dtype

    if args.calibration:
        try:
            images = encoder_int8.calibration_images(
                args.calibration, args.calibration_count, args.resize, args.crop,
                encoders.IMAGENET_MEAN, encoders.IMAGENET_STD)
            enc_tensors = encoder_int8.quantize_encoder(enc.folded(), enc.arch, enc.head,
                                                        enc.width, images, "bf16")
        except encoder_int8.CalibrationError as e:
            raise ExportError(f"--calibration: {e}") from e
        notes.append(f"encoder int8, activation ranges calibrated on {images.shape[0]} images")
    else:
        enc_tensors = [(n, a, dtype_for(a)) for n, a in enc.folded().items()]
    tensors = [("encoder." + n, a, d) for n, a, d in enc_tensors]
    transposed = transposed_convolutions(ucfg) if args.dtype == "int8" else set()
    keep = int8_keep_prefixes(args.int8_keep, ucfg)
    for key in agent.expected:
        if key.startswith("model."):
            array = agent.decoder[key].detach().float().numpy()
            name = key[len("model."):]
            if args.dtype == "int8" and np.ndim(array) >= 2:
                tensors.append(("unet." + name, *int8_unet_weight(name, array, keep, transposed)))
            else:
                tensors.append(("unet." + name, array, dtype_for(array)))
    tensors += [("normalizer." + k, agent.norm[k].numpy(), "f32") for k in NORMALIZER_KEYS]

    sources = [("agent", args.agent), ("stats", args.stats), ("config", args.config),
               ("encoder", None if args.encoder == "none" else args.encoder)]
    layout = {"joint_dim": joint_dim, "embedding_dim": enc.dim, "horizon": horizon,
              "action_dim": action_dim, "execute_steps": int(execute),
              "image_size": args.crop, "n_obs_steps": agent.n_obs}
    actions = run_config.lookup(cfg, "actions", "absolute")
    if actions not in pipeline.ACTION_LAYOUTS:
        raise ExportError(f"{args.config}: actions is {actions!r}, not one of "
                          f"{', '.join(pipeline.ACTION_LAYOUTS)}")
    if actions in pipeline.RELATIVE_LAYOUTS:
        if action_dim > joint_dim:
            raise ExportError(f"{args.config}: actions relative to the joints need an action "
                              f"per joint; action_dim {action_dim} > joint_dim {joint_dim}")
    if actions != "absolute":
        layout["actions"] = actions
    meta = common_meta(args, sources, layout, enc, args.dtype)
    if args.calibration:
        meta["provenance"]["calibration"] = {"images": int(images.shape[0]),
                                             "sources": list(args.calibration)}
    meta["unet"] = {k: (list(ucfg[k]) if k == "down_dims" else ucfg[k]) for k in UNET_ORDER}
    meta["normalizer"] = {"type": "mean_std"}
    meta["scheduler"] = sched
    return meta, tensors, notes


def int8_keep_prefixes(value, ucfg):
    """--int8-keep's U-Net name prefixes. 'auto': the outermost level, the layers that run at
    the chunk's full temporal resolution (the first down module, the last up module, the final
    conv): int8's rounding noise is independent from one row of the chunk to the next, and there
    it shows as row-to-row jitter. They are stored f16, whose products keep the activations in
    f32: bf16's rounding of the activations is noise of the same kind (docs/benchmarks.md,
    "int8": kept in f16 they bring the closed-loop median back to the f16 file's)."""
    if value == "auto":
        levels = len(ucfg["down_dims"])
        return ["down_modules.0", "final_conv"] + ([f"up_modules.{levels - 2}"] if levels > 1 else [])
    if value == "none":
        return []
    return [k for k in value.split(",") if k]


def int8_unet_weight(name, array, keep, transposed):
    """(array, dtype) of a U-Net weight of rank >= 2 (`name` without 'unet.') in an int8 file:
    symmetric int8 per output channel (axis 1 of the ConvTranspose1d weights in `transposed`),
    or f16 where a prefix of `keep` (int8_keep_prefixes) names it."""
    if any(name.startswith(k) for k in keep):
        return array, "f16"
    return weights_format.quantize_int8(array, 1 if name in transposed else 0), "i8"


def transposed_convolutions(ucfg):
    """Names of the U-Net's ConvTranspose1d weights (layout [in, out, k]): their output
    channels are axis 1."""
    net = unet.ConditionalUnet1D(
        input_dim=ucfg["input_dim"], global_cond_dim=ucfg["global_cond_dim"],
        diffusion_step_embed_dim=ucfg["diffusion_step_embed_dim"], down_dims=list(ucfg["down_dims"]),
        kernel_size=ucfg["kernel_size"], n_groups=ucfg["n_groups"],
        cond_predict_scale=ucfg["cond_predict_scale"])
    return {f"{m}.weight" for m, mod in net.named_modules()
            if isinstance(mod, torch.nn.ConvTranspose1d)}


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
    n_params = sum(int(np.prod(np.shape(a.q if d == "i8" else a))) for _, a, d in tensors)
    kind = meta.get("policy", {}).get("kind", "diffusion")
    print(f"export.py: wrote {args.out}: policy {kind}, {len(tensors)} tensors, {n_params} "
          f"values, {os.path.getsize(args.out)} bytes, encoder {meta['encoder']['arch']} "
          f"(width {meta['encoder']['width']}, head {meta['encoder']['head']}, "
          f"{meta['encoder']['output_dim']}-d), dtype {args.dtype}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
