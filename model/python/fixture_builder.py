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
from diffclone_ref import encoders, pipeline, schedulers  # noqa: E402
from diffclone_ref.unet import ConditionalUnet1D, DiffusionAgentDecoder  # noqa: E402

SIZES = {
    "tiny": {"down_dims": [32, 64, 128], "dsed": 32, "arch": "resnet18", "moco": False,
             "deltas": True},
    "full": {"down_dims": [256, 512, 1024], "dsed": 256, "arch": "resnet50", "moco": True,
             "deltas": False},
}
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

def random_encoder(arch, head, seed, calib):
    """A ResNet whose BN statistics are realistic (measured on `calib`) and then perturbed.

    Purely random running stats would let activations explode or vanish through 16 blocks; a
    train-mode pass with momentum None sets each BN's running stats to the batch's, so the eval
    network sees well-scaled activations. Perturbing them afterwards (and random affine) makes
    sure that a folding error shows in the features.
    """
    torch.manual_seed(seed)
    model = encoders.build_encoder(arch, head)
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

def run_export(ck, out, encoder, dtype, name, task="pour"):
    cmd = [sys.executable, os.path.join(HERE, "export.py"), "--agent", f"{ck}/Agent.pth",
           "--stats", f"{ck}/policy_stats.pkl", "--config", f"{ck}/hydra.yaml",
           "--encoder", encoder, "--out", out, "--dtype", dtype, "--task", task, "--name", name]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def save_npy(ref, name, array, dtype=np.float32):
    np.save(os.path.join(ref, name + ".npy"), np.ascontiguousarray(np.asarray(array, dtype=dtype)))


def check_close(what, got, want, tol):
    err = float(np.max(np.abs(np.asarray(got, np.float64) - np.asarray(want, np.float64))))
    scale = float(np.max(np.abs(want))) + 1e-12
    if not err <= tol * max(scale, 1.0):
        raise SystemExit(f"self-check failed: {what}: max |diff| {err:g} (scale {scale:g})")
    return err


def self_check(out, spec, unet, ucfg, x, cond, enc_refs):
    """Reads the exported files back and runs them: the exporter and the writer produced what
    the references used. enc_refs: {file: (head, [(input, features)])}."""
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
        if fname in enc_refs:
            head, refs = enc_refs[fname]
            folded = {k[len("encoder."):]: v for k, v in t.items() if k.startswith("encoder.")}
            enc = encoders.FoldedResNet(spec["arch"], head, folded).eval()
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

        # Agent, stats, run config.
        emb_dim = encoders.output_dim(spec["arch"])
        gcd = JOINT_DIM + emb_dim
        ucfg = {"input_dim": ACTION_DIM, "global_cond_dim": gcd,
                "diffusion_step_embed_dim": spec["dsed"], "down_dims": spec["down_dims"],
                "kernel_size": 5, "n_groups": 8, "cond_predict_scale": True}
        unet = random_unet(ucfg, 3)
        stats = make_stats(feats, gcd, 4)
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
        log("checkpoints saved")

        # The exporter runs while the references are computed.
        enc_file = f"{ck}/encoder.pth.tar"
        jobs = [("model.bin", run_export(ck, f"{out}/model.bin", enc_file, "f32",
                                         f"parity-{size}"))]
        for dt in ("bf16", "f16"):
            jobs.append((f"model_{dt}.bin", run_export(ck, f"{out}/model_{dt}.bin", enc_file, dt,
                                                       f"parity-{size}-{dt}")))
        if size == "tiny":  # A second task, for serving two models side by side.
            jobs.append(("model_scoop.bin", run_export(ck, f"{out}/model_scoop.bin", enc_file,
                                                       "f16", "parity-tiny-scoop", task="scoop")))
        if deltas is not None:
            jobs.append(("model_deltas.bin", run_export(ck, f"{out}/model_deltas.bin",
                                                        f"{ck}/deltas_encoder.pth", "f32",
                                                        f"parity-{size}-deltas")))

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
        enc_refs = {"model.bin": ("none", [(normed[i], feats[names[i]].numpy()) for i in (0, 3)])}
        if deltas is not None:
            enc_refs["model_deltas.bin"] = ("deltas_mlp", [(normed[1], deltas(normed[1:2])[0].numpy())])
        self_check(out, spec, unet, ucfg, x, cond, enc_refs)
        log("self-check of the exported files passed")
