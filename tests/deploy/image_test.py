#!/usr/bin/python3
"""The container images' steps, without a Docker engine. The Dockerfile's build stage runs
deploy/docker/stage.sh, which stages each image's folder (PREFIX/server, PREFIX/sim); its
`server` and `sim` stages each apt-install their package list (deploy/docker/server-packages.txt,
sim-packages.txt) and copy their folder:

1. The Dockerfile, minimally linted: a Debian 12 build stage that runs stage.sh, and the two
   image stages on debian:12-slim (the server the last, the default target), each installing
   its package list (deploy/docker/apt-install.sh) and copying its staged folder, with a
   numeric non-root USER and its program as the ENTRYPOINT; the server's EXPOSE of its gRPC
   and metrics ports, a HEALTHCHECK with diffclone_client health on the port it serves;
   nothing the build needs left out by .dockerignore; that build context (the tree less
   .dockerignore) configures with CMake.
2. stage.sh into a scratch prefix, with the build folder given (a no-op build when it is up to
   date): each image's programs, the default model (the same bytes as models/pour.bin) in the
   server's, the scene in the simulation's; no RPATH into the build or source tree; every
   program starts (--help).
3. The server started as its image starts it (ENTRYPOINT + CMD, with the image's paths mapped
   into its staged folder and a free port), the HEALTHCHECK command run as the image runs it
   (SERVING for diffclone.v1.Policy, and for "" as the liveness probe asks), /metrics, the
   compose file's evaluation job as the sim image runs it (diffclone_sim eval through the
   server, one short episode, rendered and written to video), then SIGTERM: a drain and exit 0.
3b. TLS as the Kubernetes components deploy/k8s/tls and deploy/k8s/mtls run it (tls_step):
   a CA and certificates made with openssl (the server's named by the probes'
   --tls_server_name), the server started with the built Deployment's args, and each exec
   probe run as written: exit 0. A plaintext probe, one with a wrong --tls_server_name, and,
   against mutual TLS, one without a client certificate must fail; without its certificate
   the server must not start.
4. Per image: every shared library its programs link (ldd) or load at run time (LD_DEBUG=libs
   during step 3: the renderer's EGL and Mesa's driver, FFmpeg, ...) belongs to a package in
   its list or in their dependencies (dpkg -S, and the Depends/Pre-Depends closure from dpkg's
   database of this machine; any installed alternative of an OR dependency counts). The
   server's list brings in none of the simulation's run-time (MuJoCo, video I/O, EGL, OSMesa).

    image_test.py SOURCE_DIR BUILD_DIR
"""

import collections
import glob
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request

import yaml

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import deploy_common as dc  # noqa: E402

# Each image (its Dockerfile stage, its stage.sh folder, its package list) and its programs; the
# first is its ENTRYPOINT.
IMAGES = {"server": ["diffclone_server", "diffclone_client", "diffclone_loadgen"],
          "sim": ["diffclone_sim", "diffclone_robot"]}
# What both run-time stages install their package list with.
APT_INSTALL = os.path.join("deploy", "docker", "apt-install.sh")
# Packages of the simulation's run-time that the server's image must not bring in: they are
# what made the single image 1.12 GB (docs/deploy.md, "Image sizes"). OpenCV among them: its
# core pulls Mesa and its codecs GDAL, and the server decodes with libjpeg and libpng.
SIM_ONLY = ("libmujoco", "libopencv", "libavcodec", "libavformat", "libegl-mesa", "libosmesa")
errors = []


def check(ok, message):
    if not ok:
        errors.append(message)
        print(f"FAIL: {message}", flush=True)
    return ok


def log(message):
    print(f"image_test: {message}", flush=True)


def runtime_packages(path):
    pkgs = []
    for line in open(path):
        pkgs += line.split("#", 1)[0].split()
    return pkgs


def package_list(name):
    return os.path.join("deploy", "docker", f"{name}-packages.txt")


def lint_dockerfile(src, df, server_defaults):
    """The staging PREFIX and {image: (stage index, folder in the image)}, or None."""
    build_image, build_name = df.stages[0] if df.stages else (None, None)
    if not check(build_image == "debian:12" and build_name, f"Dockerfile: the first stage "
                 f"should be 'FROM debian:12 AS build', got {df.stages[:1]}"):
        return None
    runs = " ".join(df.all("RUN", 0))
    check("scripts/install_deps.sh" in runs,
          "Dockerfile: the build stage should install with scripts/install_deps.sh, as CI does")
    prefix = df.image_prefix()
    check(prefix is not None and prefix.startswith("/"),
          "Dockerfile: the build stage should run deploy/docker/stage.sh /ABSOLUTE/PREFIX")
    # `docker build -t diffclone:latest .` (docs, compose, Kubernetes) gives the server.
    check(df.stages[-1][1] == "server", f"Dockerfile: the last stage, the default target, "
          f"should be the server's ('AS server'), got {df.stages[-1]}")
    with open(os.path.join(src, APT_INSTALL)) as f:
        check("--no-install-recommends" in f.read(),
              f"{APT_INSTALL}: should apt-get install --no-install-recommends")
    images = {}
    for name, programs in IMAGES.items():
        stage = df.stage(name)
        if not check(stage is not None, f"Dockerfile: no stage 'AS {name}'"):
            continue
        where = f"Dockerfile, stage {name}"
        check(df.base_image(stage) == "debian:12-slim",
              f"{where}: should be built on debian:12-slim, not {df.base_image(stage)}")
        copies = " ".join(df.all("COPY", stage))
        installs = " ".join(df.all("RUN", stage))
        check(package_list(name) in copies and APT_INSTALL in copies
              and f"{os.path.basename(APT_INSTALL)} /tmp/{name}-packages.txt" in installs,
              f"{where}: should install the packages of {package_list(name)} with "
              f"{APT_INSTALL}")
        root = df.image_root(stage)
        if not check(root is not None and root[0] == name, f"{where}: should COPY "
                     f"--from={build_name} {prefix}/{name} (stage.sh's folder for it), got "
                     f"{df.copies_from(build_name, stage)}"):
            continue
        user = df.last("USER", stage)
        uid = (user or "").split(":")[0]
        check(uid.isdigit() and int(uid) != 0, f"{where}: USER should be a numeric non-root id "
              f"(Kubernetes' runAsNonRoot), got {user}")
        entrypoint = df.exec_form(df.last("ENTRYPOINT", stage) or "")
        check(entrypoint == [f"{root[1]}/bin/{programs[0]}"], f"{where}: ENTRYPOINT should be "
              f"[\"{root[1]}/bin/{programs[0]}\"], got {entrypoint}")
        images[name] = (stage, root[1])
    if "server" not in images:
        return None

    stage, root = images["server"]
    where = "Dockerfile, stage server"
    cmd = df.exec_form(df.last("CMD", stage) or "[]") or []
    flags = dc.flags_of(cmd, server_defaults)
    for name, _ in flags:
        check(name in server_defaults, f"{where}: CMD flag --{name} is not diffclone_server's")
    port, metrics_port = dc.ports_of_service_args(flags, server_defaults)
    expected = {port} | ({metrics_port} if metrics_port > 0 else set())
    check(df.exposed_ports(stage) == expected,
          f"{where}: EXPOSE {sorted(df.exposed_ports(stage))} should be the server's ports "
          f"{sorted(expected)} (--port, --metrics_port)")
    hc = df.healthcheck(stage)
    check(hc is not None, f"{where}: no HEALTHCHECK")
    if hc:
        options, command = hc
        check(command[:2] == [f"{root}/bin/diffclone_client", "health"],
              f"{where}: HEALTHCHECK should run {root}/bin/diffclone_client health, "
              f"got {command}")
        target = dc.last_flag(dc.flags_of(command, {}), "target", "")
        check(target.endswith(f":{port}"),
              f"{where}: HEALTHCHECK --target {target} is not the served port {port}")
        check("start-period" in options, f"{where}: HEALTHCHECK needs a --start-period "
              "(warm-up takes seconds)")
        timeout = dc.parse_duration(options.get("timeout", "30s"))
        client_timeout = dc.parse_duration(dc.last_flag(dc.flags_of(command, {}), "timeout",
                                                        "30s"))
        check(client_timeout < timeout, f"{where}: the health command's --timeout "
              f"({client_timeout}s) should be below HEALTHCHECK's --timeout ({timeout}s)")
    volumes = " ".join(df.all("VOLUME", stage))
    check("/models" in volumes, f"{where}: no VOLUME /models")
    check(any(dst.startswith("/models/") for _, dst in df.copies_from(build_name, stage)),
          f"{where}: the default model should be copied into /models")
    for needed in ["CMakeLists.txt", "cmake/install.cmake", "models/pour.bin",
                   "sim_client/assets/pour.xml", "scripts/install_deps.sh",
                   "deploy/docker/stage.sh", "server/diffclone_server.cc",
                   "tests/CMakeLists.txt"] + [package_list(n) for n in IMAGES]:
        check(not dc.dockerignore_excludes(src, needed),
              f".dockerignore leaves {needed} out of the build context")
    return prefix, images


class PathMap:
    """The image's paths -> the scratch prefix's."""

    def __init__(self, pairs):
        self.pairs = sorted(pairs, key=lambda p: -len(p[0]))

    def __call__(self, text):
        text = str(text)
        if "=" in text and text.startswith("-"):
            key, _, value = text.partition("=")
            return f"{key}={self(value)}"
        for image_path, local in self.pairs:
            if text == image_path or text.startswith(image_path.rstrip("/") + "/"):
                return local + text[len(image_path):]
        return text


def package_closure(roots):
    """The packages `apt-get install roots` brings in, from dpkg's database of this machine:
    Pre-Depends and Depends, recursively; any installed alternative or provider counts."""
    fmt = "${Package}\t${db:Status-Abbrev}\t${Provides}\t${Pre-Depends}\t${Depends}\n"
    out = subprocess.run(["dpkg-query", "-W", "-f=" + fmt], capture_output=True, text=True,
                         check=True).stdout
    deps, provides = {}, collections.defaultdict(set)

    def name(item):
        return item.strip().split(" ")[0].split(":")[0]

    for line in out.splitlines():
        pkg, status, prov, pre, dep = (line.split("\t") + [""] * 5)[:5]
        if not status.startswith("ii"):
            continue
        deps[pkg] = [g for g in (pre + "," + dep).split(",") if g.strip()]
        for p in prov.split(","):
            if p.strip():
                provides[name(p)].add(pkg)
    missing = [p for p in roots if p not in deps]
    closure, todo = set(), [p for p in roots if p in deps]
    while todo:
        pkg = todo.pop()
        if pkg in closure:
            continue
        closure.add(pkg)
        for group in deps[pkg]:
            for alt in group.split("|"):
                for cand in ({name(alt)} & deps.keys()) | provides.get(name(alt), set()):
                    if cand not in closure:
                        todo.append(cand)
    return closure, missing


def owners(paths):
    """{path: package} by dpkg -S, trying each path as given, resolved, and with /usr added or
    dropped (Debian 12 merges /lib into /usr/lib, dpkg knows one of the two)."""
    candidates = {}
    for p in paths:
        forms = []
        for q in (p, os.path.realpath(p)):
            forms += [q, q[4:] if q.startswith("/usr/") else "/usr" + q]
        candidates[p] = forms
    every = sorted({f for fs in candidates.values() for f in fs})
    out = subprocess.run(["dpkg", "-S"] + every, capture_output=True, text=True).stdout
    by_path = {}
    for line in out.splitlines():
        if line.startswith("diversion "):
            continue
        pkgs, sep, path = line.rpartition(": ")
        if sep:
            by_path[path.strip()] = [x.strip().split(":")[0] for x in pkgs.split(",")]
    found = {}
    for p, forms in candidates.items():
        for f in forms:
            if f in by_path:
                found[p] = by_path[f]
                break
    return found


def ldd_paths(binary):
    out = subprocess.run(["ldd", binary], capture_output=True, text=True)
    paths, missing = set(), []
    for line in out.stdout.splitlines():
        if "not found" in line:
            missing.append(line.strip())
        m = re.search(r"(?:=>\s*)?(/\S+)\s+\(0x", line)
        if m:
            paths.add(m.group(1))
    return paths, missing


def loaded_by_ld_debug(directory):
    paths = set()
    for f in glob.glob(os.path.join(directory, "*")):
        for line in open(f, errors="replace"):
            m = re.search(r"calling init: (/\S+)", line)
            if m:
                paths.add(m.group(1))
    return paths


def copy_context(src, dest):
    for root, dirs, files in os.walk(src):
        rel = os.path.relpath(root, src)
        dirs[:] = [d for d in dirs
                   if not dc.dockerignore_excludes(src, os.path.normpath(os.path.join(rel, d)))]
        for f in files:
            r = os.path.normpath(os.path.join(rel, f))
            if not dc.dockerignore_excludes(src, r):
                os.makedirs(os.path.join(dest, os.path.dirname(r)), exist_ok=True)
                shutil.copy2(os.path.join(src, r), os.path.join(dest, r))


def wait_for_line(path, pattern, proc, seconds):
    deadline = time.time() + seconds
    while time.time() < deadline:
        text = open(path, errors="replace").read() if os.path.exists(path) else ""
        m = re.search(pattern, text)
        if m:
            return m
        if proc.poll() is not None:
            return None
        time.sleep(0.1)
    return None


def make_certificates(folder, server_name):
    """{what: path} of a CA, the server's certificate (subjectAltName DNS:server_name) and a
    client certificate, each with its key, made with openssl as docs/deploy.md makes them."""
    os.makedirs(folder, exist_ok=True)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-noenc"]
    steps = [["req", "-x509"] + ec + ["-days", "2", "-keyout", "ca.key", "-out", "ca.crt",
                                      "-subj", "/CN=diffclone-test-ca", "-addext",
                                      "basicConstraints=critical,CA:TRUE", "-addext",
                                      "keyUsage=critical,keyCertSign"]]
    exts = {"server": f"extendedKeyUsage=serverAuth\nsubjectAltName=DNS:{server_name}\n",
            "probe": "extendedKeyUsage=clientAuth\n"}
    for who, ext in exts.items():
        with open(os.path.join(folder, f"{who}.ext"), "w") as f:
            f.write(ext)
        steps += [["req"] + ec + ["-keyout", f"{who}.key", "-out", f"{who}.csr", "-subj",
                                  f"/CN=diffclone-{who}"],
                  ["x509", "-req", "-in", f"{who}.csr", "-CA", "ca.crt", "-CAkey", "ca.key",
                   "-CAcreateserial", "-days", "2", "-extfile", f"{who}.ext", "-out",
                   f"{who}.crt"]]
    for step in steps:
        o = subprocess.run(["openssl"] + step, cwd=folder, capture_output=True, text=True,
                           timeout=60)
        if not check(o.returncode == 0, f"openssl {' '.join(step)}: {o.stderr[-1000:]}"):
            return None
    return {name: os.path.join(folder, name) for name in
            ("ca.crt", "server.crt", "server.key", "probe.crt", "probe.key")}


# What each TLS flag names, as the Secret's keys hold it (docs/deploy.md, "TLS and tokens"):
# the server's own certificate and key, the CAs, and the probes' client certificate and key.
SERVER_FILES = {"tls_cert": "server.crt", "tls_key": "server.key", "tls_client_ca": "ca.crt"}
PROBE_FILES = {"tls_ca": "ca.crt", "tls_cert": "probe.crt", "tls_key": "probe.key"}
PROBES = ("startupProbe", "readinessProbe", "livenessProbe")


def tls_component(src, component):
    """The server container of deploy/k8s's Deployment built with `component`."""
    docs = dc.kustomize(os.path.join(src, "deploy", "k8s"), components=[component])
    dep = next(d for d in docs if d.get("kind") == "Deployment")
    return next(c for c in dep["spec"]["template"]["spec"]["containers"]
                if c.get("name") == "server")


def run_probe(command, env, cwd):
    t = time.time()
    p = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=60)
    return p.returncode, (p.stdout + p.stderr).strip(), time.time() - t


def write_secret(container, made, local):
    """The TLS Secret as the pod sees it: each file a server or probe flag names, holding what
    that flag wants."""
    wanted = [(v, SERVER_FILES[n]) for n, v in dc.flags_of(container["args"], {})
              if n in SERVER_FILES]
    for probe in PROBES:
        wanted += [(v, PROBE_FILES[n]) for n, v in dc.flags_of(
            container[probe]["exec"]["command"], {}) if n in PROBE_FILES]
    for path, what in wanted:
        os.makedirs(os.path.dirname(local(path)), exist_ok=True)
        shutil.copy(made[what], local(path))


def check_refuses_without_certificate(comp, argv, env, cwd):
    """A TLS server whose Secret is empty must exit, naming --tls_cert, not serve plaintext."""
    try:
        r = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=30)
        check(r.returncode != 0 and "--tls_cert" in r.stderr,
              f"{comp}: without its certificate the server should refuse to start, naming "
              f"--tls_cert: exit {r.returncode}, {r.stderr[-500:]}")
    except subprocess.TimeoutExpired:
        check(False, f"{comp}: the server ran on without its certificate")


def check_tls_probes(comp, probe_command, tls_readiness, env, cwd):
    """Against the running server: each exec probe as written passes; a plaintext probe, one
    with a wrong --tls_server_name, and (tls_readiness, for mutual TLS) tls's probe without a
    client certificate are refused. probe_command(probe) gives a probe's local command."""
    def expect(command, ok, what):
        rc, out, seconds = run_probe(command, env, cwd)
        log(f"{comp}: {what}: exit {rc} in {seconds:.2f} s")
        # Exit 1 is a failed call; 2 would be bad usage, a broken test, not a refusal.
        check(rc == 0 and out.endswith("SERVING") if ok else rc == 1,
              f"{comp}: {what}: {' '.join(command)}: exit {rc}, {out[-500:]}")

    for probe in PROBES:
        expect(probe_command(probe), True, probe)
    ready = probe_command("readinessProbe")
    # Plaintext, as the plain Deployment's probes talk.
    expect(ready[:2] + [f"--{n}={v}" for n, v in dc.flags_of(ready[2:], {})
                        if not n.startswith("tls")], False, "a plaintext probe")
    wrong = [a if not a.startswith("--tls_server_name=") else
             "--tls_server_name=wrong.invalid" for a in ready]
    if check(wrong != ready, f"{comp}: the readiness probe has no --tls_server_name="):
        expect(wrong, False, "a probe with a wrong --tls_server_name")
    if tls_readiness:
        expect(tls_readiness, False, "tls's probe, without a client certificate")
    # The server still serves: the refusals were the handshakes'.
    expect(ready, True, "the readiness probe again")


def tls_step(src, server_binary, to_local, work, env, cwd):
    """Step 3b: deploy/k8s with its tls and mtls components, as a pod runs it. server_binary is
    the image's ENTRYPOINT here (diffclone_server); to_local maps the image's paths (the
    probes' /opt/diffclone/bin/diffclone_client, the args' --weights) to local ones, and the
    Secret's mountPath is mapped into `work` here. Errors go to check()."""
    containers = {c: tls_component(src, c) for c in ("tls", "mtls")}
    names = {f for c in containers.values() for probe in PROBES
             for n, f in dc.flags_of(c[probe]["exec"]["command"], {}) if n == "tls_server_name"}
    if not check(len(names) == 1, f"the TLS probes' --tls_server_name: {names}, not one name"):
        return
    made = make_certificates(os.path.join(work, "certificates"), names.pop())
    if made is None:
        return
    for comp, container in containers.items():
        args = [str(a) for a in container["args"]]
        flags = dc.flags_of(args, {})
        mount = next((vm["mountPath"] for vm in container["volumeMounts"]
                      if dc.last_flag(flags, "tls_cert", "").startswith(vm["mountPath"] + "/")),
                     None)
        if not check(mount is not None, f"{comp}: the server has no --tls_cert on a volume"):
            continue
        local = PathMap(to_local.pairs + [(mount, os.path.join(work, f"secret-{comp}"))])
        write_secret(container, made, local)
        test_args = ["--host=127.0.0.1", "--port=0", "--metrics_port=0"]
        if comp == "tls":
            empty = PathMap(to_local.pairs + [(mount, os.path.join(work, "secret-empty"))])
            check_refuses_without_certificate(
                comp, [server_binary] + [empty(a) for a in args] + test_args, env, cwd)

        argv = [server_binary] + [local(a) for a in args] + test_args
        log(f"{comp}: server: " + " ".join(argv))
        server_log = os.path.join(work, f"server-{comp}.log")
        server = subprocess.Popen(argv, cwd=cwd, env=env, stdout=open(server_log, "w"),
                                  stderr=subprocess.STDOUT)
        try:
            m = wait_for_line(server_log, r"on 127\.0\.0\.1:(\d+) \(((?:mutual )?TLS)\), "
                              r"metrics on :\d+", server, 120)
            if not check(m is not None, f"{comp}: the server did not start with TLS:\n"
                         + open(server_log).read()[-3000:]):
                continue
            mode = "mutual TLS" if dc.last_flag(flags, "tls_client_ca") else "TLS"
            check(m.group(2) == mode, f"{comp}: the server serves {m.group(2)}, not {mode}")
            # The probes as written, with the image's paths mapped and the test's port.
            image_port, port = dc.last_flag(flags, "port"), m.group(1)

            def probe_command(probe, c=container):
                return [local(a).replace(f"localhost:{image_port}", f"localhost:{port}")
                        for a in c[probe]["exec"]["command"]]

            check_tls_probes(comp, probe_command, comp == "mtls" and probe_command(
                "readinessProbe", containers["tls"]), env, cwd)
            server.send_signal(signal.SIGTERM)
            try:
                rc = server.wait(timeout=30)
            except subprocess.TimeoutExpired:
                rc = None
            check(rc == 0, f"{comp}: the server did not exit 0 on SIGTERM (exit {rc})")
        finally:
            if server.poll() is None:
                server.kill()
                server.wait()


class Image:
    """One image as this test runs it: its Dockerfile stage's paths mapped into its staged
    folder, its environment (with LD_DEBUG tracing into its own folder) and working folder."""

    def __init__(self, name, df, stage, root, prefix, stage_dir, work):
        self.name, self.stage = name, stage
        self.staged = os.path.join(stage_dir, name)
        pairs = [(root, self.staged)]
        for source, dest in df.copies_from(df.stages[0][1], stage):
            if source.startswith(prefix + "/") and dest != root:
                pairs.append((dest, os.path.join(stage_dir, source[len(prefix) + 1:])))
        self.home = os.path.join(work, f"workdir-{name}")
        os.makedirs(self.home)
        pairs.append((df.last("WORKDIR", stage) or "/", self.home))
        self.to_local = PathMap(pairs)
        self.env = dict(os.environ)
        for key, value in df.env(stage).items():
            if key == "PATH":
                value = value.replace("$PATH", os.environ.get("PATH", ""))
                value = ":".join(self.to_local(p) for p in value.split(":"))
            self.env[key] = value
        self.ld_debug = os.path.join(work, f"ld_debug-{name}")
        os.makedirs(self.ld_debug)
        self.traced = dict(self.env, LD_DEBUG="libs",
                           LD_DEBUG_OUTPUT=os.path.join(self.ld_debug, "trace"))
        self.bins = {p: os.path.join(self.staged, "bin", p) for p in IMAGES[name]}


def check_libraries(src, image):
    """Step 4 for one image: what its programs link and loaded, from its package list."""
    roots = runtime_packages(os.path.join(src, package_list(image.name)))
    closure, not_installed = package_closure(roots)
    check(not not_installed, f"{package_list(image.name)} names packages not installed here "
          f"(scripts/install_deps.sh, or a wrong name): {not_installed}")
    libs = set()
    for p, path in image.bins.items():
        found, missing = ldd_paths(path)
        check(not missing, f"{image.name}: bin/{p}: {missing}")
        libs |= found
    loaded = loaded_by_ld_debug(image.ld_debug)
    libs |= loaded
    libs = {x for x in libs if not x.startswith(image.staged)}
    owned = owners(sorted(libs))
    failed = len(errors)
    for lib in sorted(libs):
        pkgs = owned.get(lib)
        if not check(pkgs is not None, f"{image.name}: {lib}: no Debian package owns it"):
            continue
        check(any(p in closure for p in pkgs), f"{image.name}: {lib} is from {', '.join(pkgs)}, "
              f"which {package_list(image.name)} does not bring in")
    if image.name == "server":
        heavy = sorted(p for p in closure if p.startswith(SIM_ONLY))
        check(not heavy, f"{package_list('server')} brings in the simulation's run-time: {heavy}")
    if len(errors) == failed:
        log(f"{image.name}: {len(libs)} libraries ({len(loaded)} loaded at run time) from "
            f"{len({p for v in owned.values() for p in v})} packages, all in the closure of "
            f"{package_list(image.name)} ({len(closure)} packages)")
    return loaded


def main():
    src, build = (os.path.abspath(a) for a in sys.argv[1:3])
    started = time.time()
    work = tempfile.mkdtemp(prefix="diffclone_image_test.")
    server = None
    try:
        df = dc.Dockerfile(os.path.join(src, "Dockerfile"))
        server_defaults = dc.helpfull(os.path.join(build, "server", "diffclone_server"))
        linted = lint_dockerfile(src, df, server_defaults)
        if errors or linted is None:
            return 1
        prefix, stages = linted

        # The build context Docker sends (the tree less .dockerignore) configures on its own.
        context = os.path.join(work, "context")
        copy_context(src, context)
        c = subprocess.run(["cmake", "-S", context, "-B", os.path.join(work, "context-build"),
                            "-G", "Ninja", "-DCMAKE_BUILD_TYPE=Release"], capture_output=True,
                           text=True, timeout=300)
        if not check(c.returncode == 0, "the Docker build context (less .dockerignore) does not "
                     "configure:\n" + c.stdout[-2000:] + c.stderr[-2000:]):
            return 1
        shutil.rmtree(context)

        # 2. stage.sh, as the Dockerfile's build stage runs it (BUILD_DIR aside).
        stage = os.path.join(work, "prefix")
        t = time.time()
        proc = subprocess.run([os.path.join(src, "deploy", "docker", "stage.sh"), stage],
                              env=dict(os.environ, BUILD_DIR=build), capture_output=True,
                              text=True, timeout=1500)
        log(f"stage.sh: exit {proc.returncode} in {time.time() - t:.1f} s")
        if not check(proc.returncode == 0, "stage.sh failed:\n" + proc.stdout[-3000:]
                     + proc.stderr[-3000:]):
            return 1
        check(sorted(os.listdir(stage)) == sorted(list(IMAGES) + ["models"]), f"stage.sh staged "
              f"{sorted(os.listdir(stage))}, not one folder per image {sorted(IMAGES)} and models")
        images = {n: Image(n, df, st, root, prefix, stage, work)
                  for n, (st, root) in stages.items()}
        for image in images.values():
            for p, path in image.bins.items():
                check(os.access(path, os.X_OK), f"stage.sh staged no {image.name}/bin/{p}")
            # Each image holds its own programs only: the server's none of the simulation's.
            staged = sorted(os.listdir(os.path.join(image.staged, "bin")))
            check(staged == sorted(image.bins), f"stage.sh staged {image.name}/bin/{staged}, "
                  f"not {sorted(image.bins)}")
        model = os.path.join(stage, "models", "pour.bin")
        scene = os.path.join(stage, "sim", "share", "diffclone", "sim", "pour.xml")
        check(os.path.exists(model) and open(model, "rb").read()
              == open(os.path.join(src, "models", "pour.bin"), "rb").read(),
              "stage.sh: models/pour.bin is not the repository's models/pour.bin")
        check(os.path.exists(scene), "stage.sh staged no sim/share/diffclone/sim/pour.xml")
        if errors or set(images) != set(IMAGES):
            return 1
        for image in images.values():
            for p, path in image.bins.items():
                dyn = subprocess.run(["readelf", "-d", path], capture_output=True,
                                     text=True).stdout
                for line in dyn.splitlines():
                    if "RPATH" in line or "RUNPATH" in line:
                        check(src not in line and build not in line,
                              f"bin/{p} keeps a build-tree RPATH: {line.strip()}")
                h = subprocess.run([path, "--help"], capture_output=True, text=True, timeout=60,
                                   env=image.env)
                out = h.stdout + h.stderr
                # absl's --help exits 1; diffclone_loadgen has ghz's own help and exits 0.
                check(h.returncode in (0, 1) and p in out and "--" in out
                      and "error while loading shared libraries" not in out,
                      f"bin/{p} --help: exit {h.returncode}: {out[-500:]}")

        # 3. The server as its image runs it.
        srv, sim = images["server"], images["sim"]
        entrypoint = df.exec_form(df.last("ENTRYPOINT", srv.stage))
        cmd = df.exec_form(df.last("CMD", srv.stage)) or []
        image_port, _ = dc.ports_of_service_args(dc.flags_of(cmd, server_defaults),
                                                 server_defaults)
        argv = [srv.to_local(a) for a in entrypoint + cmd] + ["--host=127.0.0.1", "--port=0",
                                                              "--metrics_port=0"]
        log("server: " + " ".join(argv))
        server_log = os.path.join(work, "server.log")
        server = subprocess.Popen(argv, cwd=srv.home, env=srv.traced,
                                  stdout=open(server_log, "w"), stderr=subprocess.STDOUT)
        m = wait_for_line(server_log, r"on 127\.0\.0\.1:(\d+), metrics on :(\d+)", server, 120)
        if not check(m is not None, "the staged server did not start:\n"
                     + open(server_log).read()[-3000:]):
            return 1
        port, metrics_port = int(m.group(1)), int(m.group(2))
        check(port != image_port, "the server ignored the test's --port=0 after CMD's --port")
        log(f"server: serving on {port}, metrics on {metrics_port}")

        _, health = df.healthcheck(srv.stage)
        health = [srv.to_local(a).replace(f"localhost:{image_port}", f"localhost:{port}")
                  for a in health]
        for extra in ([], ["--service="]):
            h = subprocess.run(health + extra, cwd=srv.home, env=srv.traced,
                               capture_output=True, text=True, timeout=30)
            check(h.returncode == 0 and h.stdout.strip() == "SERVING",
                  f"HEALTHCHECK {' '.join(health + extra)}: exit {h.returncode}, "
                  f"{h.stdout.strip()} {h.stderr.strip()}")
        metrics = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics",
                                         timeout=10).read().decode()
        check(re.search(r"^diffclone_ready(\{[^}]*\})? 1(\.0)?\s*$", metrics, re.M),
              "/metrics has no diffclone_ready 1")

        # The compose file's evaluation job against it, one short episode, as the sim image
        # (the stage compose builds it from) runs it.
        compose = yaml.safe_load(open(os.path.join(src, "deploy", "compose.yaml")))
        job = compose["services"]["eval"]
        job_image = images.get((job.get("build") or {}).get("target"))
        if not check(job_image is sim, f"compose's eval job should be built from the "
                     f"Dockerfile's sim stage, not {job.get('build')}"):
            return 1
        compose_port = None
        for n, v in dc.flags_of(job["command"], {}):
            if n == "server":
                compose_port = v
        eval_argv = [sim.to_local(a) for a in job["entrypoint"] + job["command"]]
        eval_argv = [a.replace(compose_port, f"127.0.0.1:{port}") if a == compose_port else a
                     for a in eval_argv] + ["--episodes=1", "--horizon=40"]
        log("eval: " + " ".join(eval_argv))
        t = time.time()
        e = subprocess.run(eval_argv, cwd=sim.home, env=sim.traced, capture_output=True,
                           text=True, timeout=300)
        log(f"eval: exit {e.returncode} in {time.time() - t:.1f} s")
        check(e.returncode == 0, f"compose's eval job failed: {e.stdout[-2000:]}"
              f"{e.stderr[-2000:]}")
        for flag in ("json", "video"):
            out = sim.to_local(dc.last_flag(dc.flags_of(job["command"], {}), flag, ""))
            check(out and os.path.getsize(out) > 0, f"the eval job wrote no --{flag} ({out})")

        server.send_signal(signal.SIGTERM)
        try:
            rc = server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            rc = None
        check(rc == 0 and "stopped" in open(server_log).read(),
              f"the server did not drain and exit 0 on SIGTERM (exit {rc}):\n"
              + open(server_log).read()[-2000:])
        server = None

        # 3b. The TLS components' server and exec probes.
        tls_step(src, srv.to_local(entrypoint[0]), srv.to_local, work, srv.traced, srv.home)

        # 4. Every library, linked or loaded, from its image's package list.
        for image in images.values():
            loaded = check_libraries(src, image)
            if image is sim:
                check(any("libEGL" in x or "libOSMesa" in x for x in loaded),
                      "LD_DEBUG saw no renderer library load: did the evaluation render?")
    finally:
        if server is not None:
            server.kill()
            server.wait()
        shutil.rmtree(work, ignore_errors=True)
        log(f"{'FAILED' if errors else 'passed'} in {time.time() - started:.1f} s")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
