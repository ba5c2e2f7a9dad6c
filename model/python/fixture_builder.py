"""The heavy part of make_parity_fixtures.py: models, checkpoints, exports and references.

Kept apart so that an up-to-date fixture directory is recognised without importing torch.
"""
import json
import os
import pickle
import shutil
import subprocess
import sys
import time

import numpy as np
import torch
import yaml
from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import weights_format  # noqa: E402
from diffclone_ref import baselines, encoders, pipeline, schedulers  # noqa: E402
from diffclone_ref.unet import ConditionalUnet1D, DiffusionAgentDecoder  # noqa: E402

SIZES = {
    "tiny": {"down_dims": [32, 64, 128], "dsed": 32, "arch": "resnet18", "moco": False,
             "deltas": True, "spatial": True},
    "full": {"down_dims": [256, 512, 1024], "dsed": 256, "arch": "resnet50", "moco": True,
             "deltas": False, "spatial": False},
}
# Narrow ResNets with the spatial softmax head (tiny only), sharing one agent (same K):
# (file, reference prefix, arch, width, keypoints, temperature, seed).
SPATIAL = [
    ("model_spatial.bin", "spatial_", "resnet18", 16, 16, 0.6, 11),
    ("model_spatial_r50.bin", "spatial_r50_", "resnet50", 12, 16, 1.7, 12),
]
SPATIAL_KEYPOINTS = 16
# The baselines (tiny only), on the spatial softmax encoder of model_spatial.bin:
# BC's hidden layers; VINN's keys (per image: a cluster around its keypoints, plus uniform
# ones) and k.
BC_HIDDEN = [64, 48]
VINN_PER_IMAGE, VINN_UNIFORM, VINN_K = 12, 500, 5
JOINT_DIM, HORIZON, ACTION_DIM = 7, 16, 7
UNET_T = [0, 37, 98]
# (name, source photo, size, format): the sizes the C++ preprocessing must handle.
IMAGES = [
    ("rocket_640x480", "rocket.jpg", (640, 480), "jpg"),        # the real robot's frame size
    ("coffee_320x240", "coffee.jpg", (320, 240), "png"),        # the sim's render size (upsampled)
    ("chelsea_500x333", "chelsea.jpg", (500, 333), "jpg"),      # odd size
    ("astronaut_200x150", "astronaut.jpg", (200, 150), "png"),  # smaller than 224
    ("coffee_360x480", "coffee.jpg", (360, 480), "jpg"),        # portrait
    ("astronaut_1280x720", "astronaut.jpg", (1280, 720), "jpg"),  # strong antialiased downscale
    ("rocket_orig", "rocket.jpg", None, "jpg"),                 # the shipped file as it is
]


def log(msg, t0=[time.time()]):  # noqa: B006 (start time shared by all calls)
    print(f"[{time.time() - t0[0]:6.1f}s] {msg}", flush=True)


# --- images ---------------------------------------------------------------------------------

def make_images(photos, out_dir):
    """Derives the test images; returns {name: path}. Crops to the aspect ratio, then LANCZOS."""
    os.makedirs(out_dir, exist_ok=True)
    paths = {}
    for name, src, size, fmt in IMAGES:
        path = os.path.join(out_dir, f"{name}.{fmt}")
        if size is None:
            shutil.copyfile(os.path.join(photos, src), path)
        else:
            im = Image.open(os.path.join(photos, src)).convert("RGB")
            w, h = im.size
            tw, th = size
            if w * th > h * tw:  # too wide: crop the sides
                cw = round(h * tw / th)
                im = im.crop(((w - cw) // 2, 0, (w - cw) // 2 + cw, h))
            else:
                ch = round(w * th / tw)
                im = im.crop((0, (h - ch) // 2, w, (h - ch) // 2 + ch))
            im = im.resize(size, Image.LANCZOS)
            if fmt == "jpg":
                im.save(path, quality=90)
            else:
                im.save(path)
        paths[name] = path
    return paths


def preprocessed(paths):
    """{name: [3, 224, 224] in [0, 1]}: decoded from the saved file, as the server would."""
    out = {}
    for name, path in paths.items():
        with Image.open(path) as im:
            out[name] = encoders.preprocess_pil(im)
    return out


# --- random models ----------------------------------------------------------------------------

def random_encoder(arch, head, seed, calib, width=64, num_keypoints=None, temperature=None):
    """A ResNet whose BN statistics are realistic (measured on `calib`) and then perturbed.

    Purely random running stats would let activations explode or vanish through 16 blocks; a
    train-mode pass with momentum None sets each BN's running stats to the batch's, so the eval
    network sees well-scaled activations. Perturbing them afterwards (and random affine) makes
    sure that a folding error shows in the features. A spatial softmax head gets keypoint
    weights 4x PyTorch's init (peaked attention maps, so positions matter), random biases and
    `temperature`, which the exporter must fold in.
    """
    torch.manual_seed(seed)
    model = encoders.build_encoder(arch, head, width, num_keypoints)
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    with torch.no_grad():
        for bn in bns:
            bn.weight.uniform_(0.5, 1.5)
            bn.bias.normal_(0.0, 0.1)
            bn.momentum = None
            bn.reset_running_stats()
        model.train()
        model(calib)
        model.eval()
        for bn in bns:
            bn.running_var.mul_(torch.empty_like(bn.running_var).uniform_(0.5, 2.0))
            bn.running_mean.add_(torch.randn_like(bn.running_mean) * 0.1 * bn.running_var.sqrt())
            bn.momentum = 0.1
            bn.num_batches_tracked.fill_(1000)
        if head == "spatial_softmax":
            ss = model.spatial_softmax
            ss.keypoints.weight.mul_(4.0)
            ss.keypoints.bias.normal_(0.0, 0.5)
            ss.temperature.fill_(temperature)
    return model


def random_unet(cfg, seed):
    torch.manual_seed(seed)
    unet = ConditionalUnet1D(**cfg)
    with torch.no_grad():
        for m in unet.modules():
            if isinstance(m, torch.nn.GroupNorm):
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0.0, 0.1)
            elif isinstance(m, (torch.nn.Conv1d, torch.nn.ConvTranspose1d, torch.nn.Linear)):
                m.bias.uniform_(-0.1, 0.1)
    return unet.eval()


def make_stats(features, gcd, seed):
    """DiffClone-style stats from a fake dataset: mean(0), unbiased std(0), std < 1e-4 -> 1."""
    g = torch.Generator().manual_seed(seed)
    n = 64
    feats = torch.stack(list(features.values()))
    emb = feats[torch.arange(n) % len(feats)] * (1 + 0.2 * torch.randn(n, feats.shape[1], generator=g))
    joints = 0.3 + 0.5 * torch.randn(n, JOINT_DIM, generator=g)
    inp = torch.cat([joints, emb], dim=1)[:, :gcd]
    inp[:, 3] = 0.25  # constant columns: std 0 -> replaced by 1
    inp[:, JOINT_DIM + 5] = 1.5
    actions = 0.2 + 0.4 * torch.randn(n, HORIZON * ACTION_DIM, generator=g).cumsum(0) / 8
    actions[:, 10] = -0.7
    stats = {"inp_mean": inp.mean(0), "inp_std": inp.std(0),
             "out_mean": actions.mean(0), "out_std": actions.std(0)}
    for k in ("inp_std", "out_std"):
        stats[k] = torch.where(stats[k] < 1e-4, torch.ones_like(stats[k]), stats[k])
    return stats


# --- scheduler cases ---------------------------------------------------------------------------

def scheduler_cases():
    base = dict(schedulers.DIFFCLONE_SCHEDULER)
    lin = dict(base, num_train_timesteps=1000, beta_schedule="linear", clip_sample=False)
    sd = dict(base, num_train_timesteps=1000, beta_schedule="scaled_linear", beta_start=0.00085,
              beta_end=0.012, clip_sample=False, timestep_spacing="trailing",
              set_alpha_to_one=False)
    # (config, kind, steps, eta, index into the timesteps)
    specs = [
        (base, "ddpm", 50, 0.0, 0), (base, "ddpm", 50, 0.0, 24), (base, "ddpm", 50, 0.0, -1),
        (base, "ddim", 10, 0.0, 0), (base, "ddim", 10, 0.0, -1), (base, "ddim", 16, 0.5, 7),
        (lin, "ddpm", 50, 0.0, 10), (lin, "ddim", 50, 0.5, 3),
        (dict(lin, steps_offset=1, clip_sample=True, clip_sample_range=1.5), "ddim", 20, 0.0, 0),
        (sd, "ddim", 20, 0.0, 5), (sd, "ddim", 20, 0.0, -1),
        (dict(sd, prediction_type="sample"), "ddim", 25, 0.5, 2),
        (dict(sd, timestep_spacing="leading"), "ddpm", 30, 0.0, 4),
        (dict(base, timestep_spacing="linspace"), "ddpm", 7, 0.0, 2),
        (dict(base, timestep_spacing="linspace"), "ddim", 7, 0.0, -1),
        (dict(base, timestep_spacing="trailing", prediction_type="sample"), "ddpm", 25, 0.0, 3),
        (dict(base, timestep_spacing="trailing"), "ddim", 10, 0.0, 0),
        (dict(base, clip_sample=False), "ddpm", 50, 0.0, 1),
        (dict(base, set_alpha_to_one=False), "ddim", 10, 0.0, -1),
    ]
    g = torch.Generator().manual_seed(7)
    cases = []
    for cfg, kind, n, eta, idx in specs:
        cfg = dict(cfg, default=kind, num_inference_steps=n, eta=eta)
        sched = schedulers.make_scheduler(cfg, kind)
        sched.set_timesteps(n)
        t = int(sched.timesteps[idx])
        x = 1.5 * torch.randn(HORIZON * ACTION_DIM, generator=g)
        eps = torch.randn(HORIZON * ACTION_DIM, generator=g)
        noise = torch.randn(HORIZON * ACTION_DIM, generator=g)
        prev = (sched.step(eps, t, x, noise=noise) if kind == "ddpm"
                else sched.step(eps, t, x, eta=eta, noise=noise))
        cases.append({"config": cfg, "kind": kind, "num_inference_steps": n, "eta": eta,
                      "alphas_cumprod": [float(v) for v in sched.alphas_cumprod],
                      "timesteps": [int(v) for v in sched.timesteps],
                      "x": x.tolist(), "eps": eps.tolist(), "noise": noise.tolist(), "t": t,
                      "prev": prev.tolist()})
    return cases


# --- main -----------------------------------------------------------------------------------

def save_agent(ck, spec, features, emb_dim, unet_seed, stats_seed):
    """Agent.pth, policy_stats.pkl and hydra.yaml in `ck` for a random U-Net conditioned on
    joints + `emb_dim` features; -> (unet, its config, stats)."""
    gcd = JOINT_DIM + emb_dim
    ucfg = {"input_dim": ACTION_DIM, "global_cond_dim": gcd,
            "diffusion_step_embed_dim": spec["dsed"], "down_dims": spec["down_dims"],
            "kernel_size": 5, "n_groups": 8, "cond_predict_scale": True}
    unet = random_unet(ucfg, unet_seed)
    stats = make_stats(features, gcd, stats_seed)
    decoder = DiffusionAgentDecoder(unet, **stats)
    torch.save({"epoch": 130, "optimizer": {}, "decoder": decoder.state_dict()},
               f"{ck}/Agent.pth")
    with open(f"{ck}/policy_stats.pkl", "wb") as f:
        pickle.dump({k: v.clone() for k, v in stats.items()}, f)
    hydra = {"agent": {"type": "diffusion", "in_dim": gcd, "out_dim": HORIZON * ACTION_DIM,
                       "H": HORIZON, "n_obs_steps": 1, "execute_steps": 8,
                       "unet": {"down_dims": spec["down_dims"],
                                "diffusion_step_embed_dim": spec["dsed"], "kernel_size": 5,
                                "n_groups": 8, "cond_predict_scale": True}},
             "scheduler": {"num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2",
                           "clip_sample": True, "prediction_type": "epsilon",
                           "num_inference_steps": 50}}
    with open(f"{ck}/hydra.yaml", "w") as f:
        yaml.safe_dump(hydra, f, sort_keys=False)
    return unet, ucfg, stats


def run_baseline_export(flag, ckpt, out, encoder, name, task):
    cmd = [sys.executable, os.path.join(HERE, "export.py"), flag, ckpt, "--encoder", encoder,
           "--out", out, "--task", task, "--name", name]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def save_baselines(ck, features, emb_dim, seed):
    """bc.pth and vinn.pth in `ck` (diffclone_ref.baselines' formats) for joints + `emb_dim`
    features; -> (BC model, its stats, VINN keys, VINN values).

    BC: a random MLP (biases randomized too) with make_stats' normalizer. VINN: for each image a
    cluster of keys around its features at expected squared distances spread over [0.1, 4]
    (so a query's k nearest have clearly different weights), plus uniform keys in [-1, 1] (at
    squared distances of 10 and more); values are smooth random chunks.
    """
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    obs_dim, chunk = JOINT_DIM + emb_dim, HORIZON * ACTION_DIM
    bc = baselines.BCMlp(obs_dim, chunk, BC_HIDDEN).eval()
    with torch.no_grad():
        for layer in bc.layers:
            layer.bias.uniform_(-0.2, 0.2)
    stats = make_stats(features, obs_dim, seed + 1)
    common = {"joint_dim": JOINT_DIM, "embedding_dim": emb_dim, "horizon": HORIZON,
              "action_dim": ACTION_DIM, "execute_steps": 8}
    torch.save(dict(common, kind="bc_mlp", hidden_dims=BC_HIDDEN, epoch=1,
                    model=dict(bc.state_dict()), stats={k: v.clone() for k, v in stats.items()}),
               f"{ck}/bc.pth")
    centres = torch.stack(list(features.values()))
    keys = [c + torch.randn(VINN_PER_IMAGE, emb_dim, generator=g)
            * (torch.empty(VINN_PER_IMAGE, 1).uniform_(0.1, 4.0, generator=g) / emb_dim).sqrt()
            for c in centres]
    keys.append(torch.rand(VINN_UNIFORM, emb_dim, generator=g) * 2 - 1)
    keys = torch.cat(keys)
    values = 0.3 * torch.randn(len(keys), HORIZON, ACTION_DIM, generator=g).cumsum(1) / 4 + 0.1
    values = values.reshape(len(keys), chunk)
    torch.save(dict(common, kind="vinn", k=VINN_K, keys=keys, values=values), f"{ck}/vinn.pth")
    return bc, stats, keys.numpy(), values.numpy()


def run_export(ck, out, encoder, dtype, name, task="pour", extra=()):
    cmd = [sys.executable, os.path.join(HERE, "export.py"), "--agent", f"{ck}/Agent.pth",
           "--stats", f"{ck}/policy_stats.pkl", "--config", f"{ck}/hydra.yaml",
           "--encoder", encoder, "--out", out, "--dtype", dtype, "--task", task, "--name", name,
           *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def save_npy(ref, name, array, dtype=np.float32):
    np.save(os.path.join(ref, name + ".npy"), np.ascontiguousarray(np.asarray(array, dtype=dtype)))


def check_close(what, got, want, tol):
    err = float(np.max(np.abs(np.asarray(got, np.float64) - np.asarray(want, np.float64))))
    scale = float(np.max(np.abs(want))) + 1e-12
    if not err <= tol * max(scale, 1.0):
        raise SystemExit(f"self-check failed: {what}: max |diff| {err:g} (scale {scale:g})")
    return err


def self_check(out, unet, ucfg, x, cond, enc_refs):
    """Reads the exported files back and runs them: the exporter and the writer produced what
    the references used. enc_refs: {file: (arch, head, width, [(input, features)])}."""
    names = None
    for fname in ("model.bin", "model_bf16.bin", "model_f16.bin", "model_deltas.bin"):
        if not os.path.exists(os.path.join(out, fname)) and fname == "model_deltas.bin":
            continue
        meta, t = weights_format.read(os.path.join(out, fname))  # validates every checksum
        unet_names = sorted(k for k in t if not k.startswith("encoder."))
        if names is not None and unet_names != names:
            raise SystemExit(f"self-check failed: {fname} has other U-Net/normalizer tensors")
        names = unet_names
        if fname == "model.bin":
            u = ConditionalUnet1D(**ucfg).eval()
            u.load_state_dict({k[len("unet."):]: torch.from_numpy(v) for k, v in t.items()
                               if k.startswith("unet.")})
            check_close("unet", u(x, torch.tensor(37), cond).numpy(),
                        unet(x, torch.tensor(37), cond).numpy(), 1e-6)
    for fname in ("model_bc.bin", "model_vinn.bin"):
        if not os.path.exists(os.path.join(out, fname)):
            continue
        meta, t = weights_format.read(os.path.join(out, fname))
        if meta["policy"]["kind"] != ("bc_mlp" if "bc" in fname else "vinn"):
            raise SystemExit(f"self-check failed: {fname} has policy {meta['policy']}")
    for fname, (arch, head, width, refs) in enc_refs.items():
        meta, t = weights_format.read(os.path.join(out, fname))
        got = {k: meta["encoder"][k] for k in ("arch", "head", "width")}
        if got != {"arch": arch, "head": head, "width": width}:
            raise SystemExit(f"self-check failed: {fname} has encoder {got}")
        folded = {k[len("encoder."):]: v for k, v in t.items() if k.startswith("encoder.")}
        enc = encoders.FoldedResNet(arch, head, folded, width).eval()
        for inp, feat in refs:
            check_close(f"{fname} encoder", enc(inp[None])[0].numpy(), feat, 1e-4)


def build(size, out, photos):
    """Writes every fixture file of tests/fixtures.md into `out` (an empty or cleaned directory)."""
    torch.set_num_threads(2)
    spec = SIZES[size]
    ck, ref = os.path.join(out, "checkpoints"), os.path.join(out, "ref")
    os.makedirs(ck)
    os.makedirs(ref)

    with torch.no_grad():
        paths = make_images(photos, os.path.join(out, "images"))
        pre = preprocessed(paths)
        normed = torch.stack([encoders.normalize(p) for p in pre.values()])
        log(f"{len(paths)} images")

        # Encoders, saved in DiffClone's formats.
        enc = random_encoder(spec["arch"], "none", 1, normed)
        enc_sd = enc.state_dict()
        if spec["moco"]:
            d = encoders.output_dim(spec["arch"])
            sd = {"module.encoder_q." + k: v for k, v in enc_sd.items()}
            # MoCo v2 also stores its projection head and the key encoder: the exporter drops them.
            sd["module.encoder_q.fc.0.weight"] = torch.randn(d, d) * 0.01
            sd["module.encoder_q.fc.0.bias"] = torch.zeros(d)
            sd["module.encoder_q.fc.2.weight"] = torch.randn(128, d) * 0.01
            sd["module.encoder_q.fc.2.bias"] = torch.zeros(128)
            sd["module.encoder_k.conv1.weight"] = enc_sd["conv1.weight"].clone()
            sd["module.queue"] = torch.randn(128, 64)
            torch.save({"epoch": 800, "arch": spec["arch"], "state_dict": sd, "optimizer": {}},
                       f"{ck}/encoder.pth.tar")
        else:
            sd = dict(enc_sd)  # a plain torchvision state dict keeps its 1000-way classifier
            sd["fc.weight"] = torch.randn(1000, encoders.output_dim(spec["arch"])) * 0.01
            sd["fc.bias"] = torch.zeros(1000)
            torch.save(sd, f"{ck}/encoder.pth.tar")
        feats = dict(zip(pre, enc(normed)))  # one batch: the images are independent in eval
        for n, f in feats.items():
            m = f.abs().mean().item()
            if not (torch.all(torch.isfinite(f)) and 1e-3 < m < 1e3):
                raise SystemExit(f"encoder features of {n} are not sane (mean |f| {m:g})")
            save_npy(ref, f"pre_{n}", pre[n])
            save_npy(ref, f"features_{n}", f)
        deltas = None
        if spec["deltas"]:
            deltas = random_encoder(spec["arch"], "deltas_mlp", 2, normed)
            torch.save(deltas.state_dict(), f"{ck}/deltas_encoder.pth")
            for n, f in zip(pre, deltas(normed)):
                save_npy(ref, f"deltas_features_{n}", f)
        log(f"encoder {spec['arch']} (features mean |f| "
            f"{np.mean([f.abs().mean().item() for f in feats.values()]):.3g})")

        # Narrow ResNets with the spatial softmax head, as the training code saves them (a
        # plain state dict), and their own agent: global_cond_dim = 7 + 2K.
        spatial = {}
        if spec["spatial"]:
            ck_sp = os.path.join(ck, "spatial")
            os.makedirs(ck_sp)
            for fname, prefix, arch, width, k, temp, seed in SPATIAL:
                model = random_encoder(arch, "spatial_softmax", seed, normed, width, k, temp)
                torch.save(model.state_dict(), f"{ck_sp}/{prefix}encoder.pth")
                f = model(normed)
                if not (torch.all(torch.isfinite(f)) and 0.05 < f.abs().max().item() <= 1):
                    raise SystemExit(f"{fname}: spatial softmax outputs are not sane")
                for n, v in zip(pre, f):
                    save_npy(ref, f"{prefix}features_{n}", v)
                spatial[fname] = (prefix, arch, width, model, dict(zip(pre, f)))
                log(f"spatial encoder {arch} width {width}, {k} keypoints "
                    f"(|x|, |y| mean {f.abs().mean().item():.3g}, max {f.abs().max().item():.3g})")

        # Agent, stats, run config.
        emb_dim = encoders.output_dim(spec["arch"])
        gcd = JOINT_DIM + emb_dim
        unet, ucfg, stats = save_agent(ck, spec, feats, emb_dim, 3, 4)
        if spatial:
            sp_feats = spatial["model_spatial.bin"][4]
            sp_unet, _, sp_stats = save_agent(ck_sp, spec, sp_feats, 2 * SPATIAL_KEYPOINTS, 13, 14)
        log("checkpoints saved")

        # The exporter runs while the references are computed.
        enc_file = f"{ck}/encoder.pth.tar"
        jobs = [("model.bin", run_export(ck, f"{out}/model.bin", enc_file, "f32",
                                         f"parity-{size}"))]
        for dt in ("bf16", "f16", "int8"):
            # int8: the encoder too, calibrated on the source photos (the test images are
            # crops and resizes of them).
            extra = ("--calibration", photos) if dt == "int8" else ()
            jobs.append((f"model_{dt}.bin", run_export(ck, f"{out}/model_{dt}.bin", enc_file, dt,
                                                       f"parity-{size}-{dt}", extra=extra)))
        if size == "tiny":  # A second task, for serving two models side by side.
            jobs.append(("model_scoop.bin", run_export(ck, f"{out}/model_scoop.bin", enc_file,
                                                       "f16", "parity-tiny-scoop", task="scoop")))
        if deltas is not None:
            jobs.append(("model_deltas.bin", run_export(ck, f"{out}/model_deltas.bin",
                                                        f"{ck}/deltas_encoder.pth", "f32",
                                                        f"parity-{size}-deltas")))
        for fname, (prefix, *_rest) in spatial.items():
            jobs.append((fname, run_export(ck_sp, f"{out}/{fname}", f"{ck_sp}/{prefix}encoder.pth",
                                           "f32", f"parity-{size}-{prefix[:-1]}")))
        if spatial:  # The baselines on the narrow ResNet-18's keypoints, served beside model.bin.
            bc, bc_stats, vinn_keys, vinn_values = save_baselines(
                ck_sp, sp_feats, 2 * SPATIAL_KEYPOINTS, 16)
            for flag, fname, task in (("--bc", "model_bc.bin", "pour_bc"),
                                      ("--vinn", "model_vinn.bin", "pour_vinn")):
                jobs.append((fname, run_baseline_export(
                    flag, f"{ck_sp}/{flag[2:]}.pth", f"{out}/{fname}",
                    f"{ck_sp}/spatial_encoder.pth", f"parity-{size}-{task}", task)))

        # U-Net references.
        g = torch.Generator().manual_seed(5)
        x = torch.randn(3, HORIZON, ACTION_DIM, generator=g)
        cond = torch.randn(3, gcd, generator=g)
        save_npy(ref, "unet_x", x)
        save_npy(ref, "unet_cond", cond)
        save_npy(ref, "unet_t", UNET_T, np.int64)
        save_npy(ref, "unet_out", pipeline.unet_outputs(unet, x, cond, UNET_T))
        log("unet refs")

        # Policy references: raw observations (joints + the encoder's features of two images).
        names = list(feats)
        joints = 0.3 + 0.5 * torch.randn(2, JOINT_DIM, generator=g)
        obs = torch.cat([joints, torch.stack([feats[names[0]], feats[names[1]]])], dim=1)
        save_npy(ref, "policy_obs", obs)
        sched = dict(schedulers.DIFFCLONE_SCHEDULER)
        kw = {"horizon": HORIZON, "action_dim": ACTION_DIM}
        ddim_noise = torch.randn(2, HORIZON, ACTION_DIM, generator=g)
        save_npy(ref, "ddim_noise", ddim_noise)
        save_npy(ref, "ddim_actions", pipeline.sample_actions(
            unet, sched, "ddim", 10, obs, stats, ddim_noise, eta=0.0, **kw))
        log("ddim refs")
        ddpm_noise = torch.randn(2, HORIZON, ACTION_DIM, generator=g)
        step_noise = torch.randn(50, 2, HORIZON, ACTION_DIM, generator=g)
        save_npy(ref, "ddpm_noise", ddpm_noise)
        save_npy(ref, "ddpm_step_noise", step_noise)
        save_npy(ref, "ddpm_actions", pipeline.sample_actions(
            unet, sched, "ddpm", 50, obs, stats, ddpm_noise, step_noise, **kw))
        log("ddpm refs")
        if spatial:  # The spatial model's policy: joints + keypoints of the same two images.
            sp_obs = torch.cat([joints, torch.stack([sp_feats[names[0]], sp_feats[names[1]]])],
                               dim=1)
            sp_noise = torch.randn(2, HORIZON, ACTION_DIM, generator=g)
            save_npy(ref, "spatial_policy_obs", sp_obs)
            save_npy(ref, "spatial_ddim_noise", sp_noise)
            save_npy(ref, "spatial_ddim_actions", pipeline.sample_actions(
                sp_unet, sched, "ddim", 10, sp_obs, sp_stats, sp_noise, eta=0.0, **kw))
            log("spatial refs")
            # The baselines on joints + the keypoints of three images (float32 BC, float64
            # VINN), and VINN's neighbours (nearest first) and normalized weights.
            names3 = names[:3]
            bl_joints = 0.3 + 0.5 * torch.randn(3, JOINT_DIM, generator=g)
            bl_emb = torch.stack([sp_feats[n] for n in names3])
            bl_obs = torch.cat([bl_joints, bl_emb], dim=1)
            save_npy(ref, "baseline_obs", bl_obs)
            save_npy(ref, "bc_actions",
                     baselines.bc_predict(bc, bc_stats, bl_obs).reshape(3, HORIZON, ACTION_DIM))
            save_npy(ref, "vinn_actions", baselines.vinn_predict(
                vinn_keys, vinn_values, bl_emb.numpy(), VINN_K).reshape(3, HORIZON, ACTION_DIM))
            nb = [baselines.vinn_neighbours(vinn_keys, e, VINN_K) for e in bl_emb.numpy()]
            save_npy(ref, "vinn_neighbours", [i for i, _, _ in nb], np.int64)
            save_npy(ref, "vinn_weights", [w for _, _, w in nb])
            log("baseline refs (VINN weights %s)" % np.round(nb[0][2], 3).tolist())
        with open(f"{ref}/scheduler_cases.json", "w") as f:
            json.dump(scheduler_cases(), f)

        failed = []
        for name, job in jobs:  # wait for every job before reporting, leaving none behind
            text, _ = job.communicate()
            print(text.strip())
            if job.returncode != 0:
                failed.append(f"{name} (exit {job.returncode})")
        if failed:
            raise SystemExit(f"export failed: {', '.join(failed)}")
        log("exports done")
        arch = spec["arch"]
        enc_refs = {"model.bin": (arch, "none", 64,
                                  [(normed[i], feats[names[i]].numpy()) for i in (0, 3)])}
        if deltas is not None:
            enc_refs["model_deltas.bin"] = (arch, "deltas_mlp", 64,
                                            [(normed[1], deltas(normed[1:2])[0].numpy())])
        for fname, (_, sp_arch, width, _, sp_f) in spatial.items():
            enc_refs[fname] = (sp_arch, "spatial_softmax", width,
                               [(normed[i], sp_f[names[i]].numpy()) for i in (0, 2)])
        self_check(out, unet, ucfg, x, cond, enc_refs)
        log("self-check of the exported files passed")
