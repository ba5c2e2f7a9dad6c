#!/usr/bin/python3
"""The deployment files agree with each other and with the programs they run:
deploy/k8s/*.yaml, deploy/compose.yaml, deploy/prometheus/prometheus.yml and the Dockerfile,
against the flags of the built diffclone_server, diffclone_client and diffclone_sim
(their --helpfull). The Kubernetes checks run on deploy/k8s as it is, and again on it with each
of its TLS components (deploy/k8s/tls, deploy/k8s/mtls), as kustomize builds it: the JSON 6902
patches are applied here in Python (deploy_common.kustomize), since CI has no kubectl. What is
checked is listed in check_all's and check_k8s's comments. Then the same checks run on broken
copies (a wrong port, a missing probe, ...), each of which must fail: the test can fail. Where
kubectl is installed, `kubectl kustomize` must build each variant, and build what the Python
rendering built.

    manifests_test.py SOURCE_DIR BUILD_DIR
"""

import copy
import glob
import os
import re
import shutil
import subprocess
import sys
import tempfile

import yaml

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import deploy_common as dc  # noqa: E402

POLICY_SERVICE = "diffclone.v1.Policy"
MARGIN_S = 5  # terminationGracePeriodSeconds must exceed preStop + --grace_period by this
# The probes and the grpc.health.v1 service each checks ("" is the server as a whole).
PROBES = (("readinessProbe", POLICY_SERVICE), ("livenessProbe", ""),
          ("startupProbe", POLICY_SERVICE))
# An exec probe's --timeout must end this much before kubelet's timeoutSeconds: the rest is for
# the client process to start, inside the container's CPU quota.
PROBE_MARGIN_S = 0.5
# The server flags each TLS component of deploy/k8s must turn on.
COMPONENT_FLAGS = {"tls": ("tls_cert", "tls_key"),
                   "mtls": ("tls_cert", "tls_key", "tls_client_ca")}


def yaml_files(folder):
    """{file name: its documents} of the YAML files in folder."""
    return {os.path.basename(path): [d for d in yaml.safe_load_all(open(path)) if d]
            for path in sorted(glob.glob(os.path.join(folder, "*.y*ml")))}


def load(src):
    k8s = os.path.join(src, "deploy", "k8s")
    components = {os.path.basename(os.path.dirname(k)): yaml_files(os.path.dirname(k))
                  for k in sorted(glob.glob(os.path.join(k8s, "*", "kustomization.yaml")))}
    return {
        "k8s": yaml_files(k8s),
        "components": components,
        "kustomization_text": open(os.path.join(k8s, "kustomization.yaml")).read(),
        "compose": yaml.safe_load(open(os.path.join(src, "deploy", "compose.yaml"))),
        "prometheus": yaml.safe_load(open(os.path.join(src, "deploy", "prometheus",
                                                       "prometheus.yml"))),
        "dockerfile": dc.Dockerfile(os.path.join(src, "Dockerfile")),
        "deploy_md": open(os.path.join(src, "docs", "deploy.md")).read(),
        "install_cmake": open(os.path.join(src, "cmake", "install.cmake")).read(),
        "src": src,
    }


def proto_policy_service(src):
    text = open(os.path.join(src, "proto", "diffclone", "v1", "policy.proto")).read()
    package = re.search(r"^package\s+([\w.]+);", text, re.M).group(1)
    service = re.search(r"^service\s+(Policy)\b", text, re.M).group(1)
    return f"{package}.{service}"


def reader(m):
    """deploy_common.kustomize's file reads, served from m (paths relative to deploy/k8s), so
    that a broken copy of m builds broken."""
    def read(path):
        folder, name = os.path.split(os.path.normpath(path))
        files = m["k8s"] if folder == "" else m["components"].get(folder, {})
        if name not in files:
            raise KeyError(f"deploy/k8s/{os.path.normpath(path)} does not exist")
        return files[name]
    return read


def secret_keys(markdown, secret):
    """The keys (--from-file=KEY=FILE) of each `create secret generic SECRET` command in the
    docs, as sets."""
    text = markdown.replace("\\\n", " ")
    return [set(re.findall(r"--from-file=([^=\s]+)=", line)) for line in text.splitlines()
            if re.search(rf"create secret generic {re.escape(secret)}(\s|$)", line)]


def uncomment_last(text):
    """text with its last run of "# " comment lines uncommented: what docs/deploy.md has users
    do to kustomization.yaml's commented-out `components` to turn TLS on."""
    lines = text.rstrip("\n").split("\n")
    i = len(lines)
    while i > 0 and lines[i - 1].startswith("# "):
        i -= 1
    return "\n".join(lines[:i] + [line[2:] for line in lines[i:]]) + "\n"


def mount_of(path, mounts):
    """The mountPath (of {mountPath: volume}) that path lies under, or None."""
    found = [mp for mp in mounts if str(path).startswith(mp + "/")]
    return max(found, key=len) if found else None


def subset(small, big):
    return bool(small) and all(big.get(k) == v for k, v in small.items())


def sleep_seconds(container):
    pre = (container.get("lifecycle") or {}).get("preStop") or {}
    if "sleep" in pre:
        return float(pre["sleep"]["seconds"])
    command = (pre.get("exec") or {}).get("command") or []
    if command and os.path.basename(command[0]) == "sleep":
        return dc.parse_duration(command[1])
    return 0.0


def image_stage(df, name):
    """(stage index, stage name, folder in the image) of the Dockerfile stage that copies
    stage.sh's folder for the image `name` (server, sim); (None, None, "") if none does."""
    for i, (_, stage_name) in enumerate(df.stages):
        root = df.image_root(i)
        if root and root[0] == name:
            return i, stage_name, root[1]
    return None, None, ""


def check_all(m, programs):
    errors = []

    def check(ok, message):
        if not ok:
            errors.append(message)
        return ok

    server_flags, client_flags, sim_flags = programs
    docs = [(f, d) for f, ds in m["k8s"].items() for d in ds]
    by_kind = {}
    for f, d in docs:
        by_kind.setdefault(d.get("kind"), []).append((f, d))
    for kind in ("Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget",
                 "Kustomization"):
        check(kind in by_kind, f"deploy/k8s has no {kind}")
    if errors:
        return errors

    # Namespace-agnostic, and kustomization.yaml lists every manifest.
    for f, d in docs:
        check("namespace" not in (d.get("metadata") or {}) and "namespace" not in d,
              f"{f}: {d.get('kind')} names a namespace; the manifests are namespace-agnostic")
    kust_file, kust = by_kind["Kustomization"][0]
    listed = set(kust.get("resources", []))
    manifests = {f for f, d in docs if d.get("kind") != "Kustomization"}
    check(listed == manifests, f"{kust_file}: resources {sorted(listed)} should be every "
          f"manifest {sorted(manifests)}")

    ports = check_k8s(docs, "", m, programs, check, kust)
    if ports is None:
        return errors
    port, metrics_port = ports

    # TLS: deploy/k8s with each of its components, as kustomize builds it, passes the same
    # checks, with exec probes over TLS in place of kubelet's gRPC probes (check_tls).
    for comp in COMPONENT_FLAGS:
        check(comp in m["components"], f"deploy/k8s has no {comp}/ component")
    # Uncommenting kustomization.yaml's last lines, as the docs say, turns tls on.
    try:
        on = yaml.safe_load(uncomment_last(m["kustomization_text"])) or {}
    except yaml.YAMLError as e:
        on = {"error": str(e)}
    check(on.get("components") == ["tls"] and on.get("resources") == kust.get("resources"),
          f"{kust_file}: uncommenting its last lines should add `components: [tls]`, not "
          f"{on.get('components', on.get('error'))}")
    for comp in [c for c in COMPONENT_FLAGS if c in m["components"]] + \
            sorted(m["components"].keys() - COMPONENT_FLAGS.keys()):
        where = f"deploy/k8s + {comp}/"
        try:
            built = dc.kustomize(".", reader(m), components=[comp])
        except (KeyError, IndexError, ValueError, TypeError) as e:
            check(False, f"{where}: does not build: {e}")
            continue
        for d in built:
            check("namespace" not in (d.get("metadata") or {}),
                  f"{where}: {d.get('kind')} names a namespace")
        check_k8s([(where, d) for d in built], comp, m, programs, check, kust)

    # The Dockerfile: the server's image is the default target (the last stage), with EXPOSE
    # and HEALTHCHECK on the ports its CMD serves; the simulation's is a stage of its own.
    df = m["dockerfile"]
    srv_stage, srv_name, _ = image_stage(df, "server")
    sim_stage, sim_name, sim_root = image_stage(df, "sim")
    if not check(srv_stage is not None and sim_stage is not None, "Dockerfile: needs a stage "
                 "that copies stage.sh's server folder and one that copies its sim folder"):
        return errors
    check(srv_stage == df.final_stage, f"Dockerfile: the server's stage {srv_name} should be "
          "the last, so that `docker build -t diffclone:latest .` builds the server")
    cmd = df.exec_form(df.last("CMD", srv_stage) or "[]") or []
    img_port, img_metrics = dc.ports_of_service_args(dc.flags_of(cmd, server_flags),
                                                     server_flags)
    check(df.exposed_ports(srv_stage) == {img_port, img_metrics}, f"Dockerfile: EXPOSE "
          f"{sorted(df.exposed_ports(srv_stage))} is not --port {img_port} and --metrics_port "
          f"{img_metrics}")
    hc = df.healthcheck(srv_stage)
    if check(hc is not None, "Dockerfile: no HEALTHCHECK"):
        hc_flags = dc.flags_of(hc[1], client_flags)
        for flag, _ in hc_flags:
            check(flag in client_flags, f"Dockerfile: HEALTHCHECK flag --{flag} is not "
                  "diffclone_client's")
        target = dc.last_flag(hc_flags, "target", "")
        check(target.endswith(f":{img_port}"), f"Dockerfile: HEALTHCHECK --target {target} "
              f"is not the image's --port {img_port}")
        check(dc.unquote_default(dc.last_flag(hc_flags, "service",
                                              client_flags.get("service", ""))) == POLICY_SERVICE,
              f"Dockerfile: HEALTHCHECK should check {POLICY_SERVICE}")
    check(port == img_port and metrics_port == img_metrics, f"{by_kind['Deployment'][0][0]}: "
          f"ports {port}, {metrics_port} differ from the image's {img_port}, {img_metrics}")

    # Compose: the server's flags and ports, a stop grace period above its drain, the eval job
    # on the server's service name and port with diffclone_sim's flags, Prometheus on the
    # metrics port.
    services = m["compose"].get("services", {})
    if not check({"server", "eval", "prometheus"} <= services.keys(),
                 "deploy/compose.yaml: needs services server, eval and prometheus"):
        return errors
    srv = services["server"]
    # Each service runs its own image: the server the server's stage, the evaluation job the
    # simulation's, under two names (one name for both would make each build overwrite the
    # other's image).
    job = services["eval"]
    for service, stage_name in (("server", srv_name), ("eval", sim_name)):
        target = (services[service].get("build") or {}).get("target")
        check(target == stage_name, f"compose.yaml: {service} should be built from the "
              f"Dockerfile's stage {stage_name}, not {target}")
    check(srv.get("image") and job.get("image") and srv.get("image") != job.get("image"),
          f"compose.yaml: server and eval should name two images, not {srv.get('image')} and "
          f"{job.get('image')}")
    srv_cmd = srv.get("command", cmd)
    srv_flags = dc.flags_of(srv_cmd, server_flags)
    for flag, _ in srv_flags:
        check(flag in server_flags, f"compose.yaml: server flag --{flag} is not diffclone_server's")
    c_port, c_metrics = dc.ports_of_service_args(srv_flags, server_flags)
    container_ports = {int(str(p).split(":")[-1].split("/")[0]) for p in srv.get("ports", [])}
    check(container_ports == {c_port, c_metrics}, f"compose.yaml: server ports "
          f"{sorted(container_ports)} are not --port {c_port} and --metrics_port {c_metrics}")
    check((c_port, c_metrics) == (img_port, img_metrics),
          "compose.yaml: the server's ports differ from the image's EXPOSE")
    c_grace = dc.parse_duration(dc.last_flag(srv_flags, "grace_period",
                                             dc.unquote_default(server_flags["grace_period"])))
    check(dc.parse_duration(srv.get("stop_grace_period", "10s")) > c_grace,
          f"compose.yaml: stop_grace_period should exceed the server's --grace_period {c_grace:g} s")
    check("healthcheck" not in srv or not srv["healthcheck"].get("disable"),
          "compose.yaml: the server should keep the image's HEALTHCHECK")
    prefix = sim_root
    check(job.get("entrypoint") == [f"{prefix}/bin/diffclone_sim"],
          f"compose.yaml: eval's entrypoint should be {prefix}/bin/diffclone_sim")
    job_cmd = [str(x) for x in job.get("command", [])]
    check(job_cmd[:1] == ["eval"], "compose.yaml: eval should run diffclone_sim eval")
    job_flags = dc.flags_of(job_cmd, sim_flags)
    for flag, _ in job_flags:
        check(flag in sim_flags, f"compose.yaml: eval flag --{flag} is not diffclone_sim's")
    check(dc.last_flag(job_flags, "server") == f"server:{c_port}",
          f"compose.yaml: eval's --server should be server:{c_port}")
    scene = dc.last_flag(job_flags, "scene") or ""
    check(scene.startswith(prefix + "/share/")
          and f"DESTINATION {os.path.dirname(scene[len(prefix) + 1:])}" in m["install_cmake"],
          f"compose.yaml: eval's --scene {scene} should be the installed scene (the compiled-in "
          "default points into the source tree)")
    depends = job.get("depends_on", {})
    check(isinstance(depends, dict) and depends.get("server", {}).get("condition")
          == "service_healthy", "compose.yaml: eval should wait for the server's health")
    targets = [t for sc in m["prometheus"].get("scrape_configs", [])
               for s in sc.get("static_configs", []) for t in s.get("targets", [])]
    check(f"server:{c_metrics}" in targets, f"prometheus.yml: no scrape target server:{c_metrics}")
    prom_mounts = [str(v) for v in services["prometheus"].get("volumes", [])]
    check(any(v.startswith("./prometheus/prometheus.yml:") for v in prom_mounts),
          "compose.yaml: Prometheus should mount ./prometheus/prometheus.yml")
    return errors


def check_k8s(docs, component, m, programs, check, kust):
    """The Kubernetes objects in docs ([(file, document)]): deploy/k8s's own, or those kustomize
    builds with `component` (tls, mtls) added. (--port, --metrics_port), or None when there is
    no server to check."""
    server_flags, client_flags, _ = programs
    by_kind = {}
    for f, d in docs:
        by_kind.setdefault(d.get("kind"), []).append((f, d))
    for kind in ("Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget"):
        if not check(kind in by_kind, f"{docs[0][0] if docs else 'deploy/k8s'}: no {kind}"):
            return None

    dep_file, dep = by_kind["Deployment"][0]
    name = dep["metadata"]["name"]
    spec = dep["spec"]
    pod = spec["template"]
    pod_labels = pod["metadata"].get("labels", {})
    check(subset(spec["selector"].get("matchLabels", {}), pod_labels),
          f"{dep_file}: the selector does not match the pod template's labels")
    pod_spec = pod["spec"]
    containers = pod_spec["containers"]
    server = next((c for c in containers if c.get("name") == "server"
                   or "--weights" in " ".join(map(str, c.get("args", [])))), None)
    if not check(server is not None, f"{dep_file}: no server container (with --weights args)"):
        return None
    args = [str(a) for a in server.get("args", [])]
    check(not server.get("command"), f"{dep_file}: the server container should keep the "
          "image's ENTRYPOINT (diffclone_server) and pass args only")

    # Every flag exists; the ports and the grace period come from them (or the defaults).
    flags = dc.flags_of(args, server_flags)
    for flag, _ in flags:
        check(flag in server_flags, f"{dep_file}: --{flag} is not a flag of diffclone_server "
              "(diffclone_server --helpfull)")
    for flag in ("port", "metrics_port", "grace_period", "weights"):
        check(dc.last_flag(flags, flag) is not None,
              f"{dep_file}: the args should set --{flag} explicitly")
    for flag in COMPONENT_FLAGS.get(component, ()):
        check(dc.last_flag(flags, flag), f"{dep_file}: the {component} component should give "
              f"the server --{flag}")
    port, metrics_port = dc.ports_of_service_args(flags, server_flags)
    grace = dc.parse_duration(dc.last_flag(flags, "grace_period",
                                           dc.unquote_default(server_flags["grace_period"])))

    # Container ports are the server's.
    cports = {p.get("name"): p["containerPort"] for p in server.get("ports", [])}
    check(cports.get("grpc") == port, f"{dep_file}: containerPort 'grpc' {cports.get('grpc')} "
          f"is not the server's --port {port}")
    if metrics_port > 0:
        check(cports.get("metrics") == metrics_port, f"{dep_file}: containerPort 'metrics' "
              f"{cports.get('metrics')} is not the server's --metrics_port {metrics_port}")
    check(set(cports.values()) <= {port, metrics_port},
          f"{dep_file}: container ports {sorted(cports.values())} the server does not serve")

    # Probes: native gRPC on the server's port; readiness and startup on the policy service,
    # liveness on the empty service (the server as a whole). A TLS server (--tls_cert) has
    # exec probes instead, checked with its Secret by check_tls.
    tls_volume = None
    if dc.last_flag(flags, "tls_cert") is not None:
        headless = [svc["metadata"]["name"] for _, svc in by_kind["Service"]
                    if svc["spec"].get("clusterIP") == "None"]
        tls_volume = check_tls(dep_file, pod["spec"], server, flags, port, headless, m,
                               client_flags, check)
    for probe, service in PROBES if tls_volume is None else ():
        p = server.get(probe)
        if not check(p is not None and "grpc" in p, f"{dep_file}: no gRPC {probe}"):
            continue
        check(p["grpc"].get("port") == port, f"{dep_file}: {probe} port "
              f"{p['grpc'].get('port')} is not the server's --port {port}")
        check(p["grpc"].get("service", "") == service,
              f"{dep_file}: {probe} should check service '{service}', got "
              f"'{p['grpc'].get('service', '')}'")
    check(dc.unquote_default(client_flags.get("service", "")) == POLICY_SERVICE,
          f"diffclone_client health's default --service is not {POLICY_SERVICE}")
    check(proto_policy_service(m["src"]) == POLICY_SERVICE,
          f"proto/diffclone/v1/policy.proto's service is not {POLICY_SERVICE}")

    # Shutdown: preStop, then the drain's grace period, inside terminationGracePeriodSeconds;
    # liveness does not kill a draining pod first.
    pre_stop = sleep_seconds(server)
    tgps = pod_spec.get("terminationGracePeriodSeconds", 30)
    check(tgps >= pre_stop + grace + MARGIN_S, f"{dep_file}: terminationGracePeriodSeconds "
          f"{tgps} should be at least preStop {pre_stop:g} s + --grace_period {grace:g} s + "
          f"{MARGIN_S} s")
    live = server.get("livenessProbe") or {}
    check(live.get("periodSeconds", 10) * live.get("failureThreshold", 3) >= pre_stop + grace,
          f"{dep_file}: the liveness probe could kill a draining pod before --grace_period ends")

    # Resources: CPU requests (the HPA's basis) and limits; --threads = the CPU limit.
    res = server.get("resources", {})
    for kind in ("requests", "limits"):
        for r in ("cpu", "memory"):
            check(r in res.get(kind, {}), f"{dep_file}: no {kind}.{r} for the server")
    cpu_limit = str(res.get("limits", {}).get("cpu", ""))
    threads = dc.last_flag(flags, "threads")
    if cpu_limit.isdigit():
        check(threads is not None and int(threads) == int(cpu_limit),
              f"{dep_file}: --threads {threads} should equal the CPU limit {cpu_limit} (the "
              "default is one thread per CPU of the node)")

    # The model from a volume: every --weights file lies on a mounted volume.
    volumes = {v["name"]: v for v in pod_spec.get("volumes", [])}
    mounts = {vm["mountPath"].rstrip("/"): vm["name"] for vm in server.get("volumeMounts", [])}
    for c in containers + pod_spec.get("initContainers", []):
        for vm in c.get("volumeMounts", []):
            check(vm["name"] in volumes, f"{dep_file}: {c['name']} mounts an undefined volume "
                  f"{vm['name']}")
    weights = [w for n, v in flags if n == "weights" for w in (v or "").split(",") if w]
    for w in weights:
        mount = next((mp for mp in mounts if w.startswith(mp + "/")), None)
        check(mount is not None, f"{dep_file}: --weights {w} is on no volume of the server")
        if mount is None:
            continue
        # What fills that volume by default: an init container copying the image's model.
        seeded = False
        for init in pod_spec.get("initContainers", []):
            cmd = [str(x) for x in init.get("command", []) + init.get("args", [])]
            init_mounts = {vm["mountPath"].rstrip("/"): vm["name"]
                           for vm in init.get("volumeMounts", [])}
            if mounts[mount] in init_mounts.values() and os.path.basename(w) in " ".join(cmd):
                seeded = True
                # It copies from the image's own copy of the model, which its mounts must not
                # hide: a file the server stage COPYs from the build stage.
                srv_stage = image_stage(m["dockerfile"], "server")[0]
                build_stage = m["dockerfile"].stages[0][1]
                image_files = [dst for _, dst in m["dockerfile"].copies_from(build_stage,
                                                                            srv_stage)]
                sources = [word for word in cmd[1:] if word.startswith("/")
                           and os.path.basename(word) == os.path.basename(w)]
                check(sources, f"{dep_file}: {init['name']} names no file of the image to copy")
                for word in sources:
                    check(word in image_files, f"{dep_file}: {init['name']} copies {word}, "
                          "which the Dockerfile's server stage does not put in the image")
                    hidden = [mp for mp in init_mounts if word.startswith(mp + "/")]
                    check(not hidden, f"{dep_file}: {init['name']} copies {word} from under "
                          f"its own volume mount {hidden}, not from the image")
        check(seeded, f"{dep_file}: nothing puts {os.path.basename(w)} into the "
              f"'{mounts[mount]}' volume (an init container copying the image's model)")
    for v in volumes.values():
        if "secret" in v and v["name"] != tls_volume:
            check(v["secret"].get("optional") is True, f"{dep_file}: Secret volume {v['name']} "
                  "should be optional (TLS and tokens are opt-in)")

    # The pods run as the image's user; the images are the kustomization's, and the server's
    # image (compose's server image: the init container copies the model out of it too).
    srv_stage = image_stage(m["dockerfile"], "server")[0]
    uid = (m["dockerfile"].last("USER", srv_stage) or "").split(":")[0]
    check(str(pod_spec.get("securityContext", {}).get("runAsUser")) == uid,
          f"{dep_file}: runAsUser should be the image's USER {uid}")
    image_names = {i["name"] for i in kust.get("images", [])}
    server_image = str(m["compose"].get("services", {}).get("server", {}).get("image", ""))
    for c in containers + pod_spec.get("initContainers", []):
        check(c["image"].split(":")[0] in image_names, f"{dep_file}: {c['name']}'s image "
              f"{c['image']} is not in kustomization.yaml's images")
        check(c["image"].split(":")[0] == server_image.split(":")[0], f"{dep_file}: "
              f"{c['name']}'s image {c['image']} is not the server's image {server_image}")

    # Prometheus' annotations name the metrics port.
    annotations = pod["metadata"].get("annotations", {})
    if metrics_port > 0 and "prometheus.io/port" in annotations:
        check(str(annotations["prometheus.io/port"]) == str(metrics_port),
              f"{dep_file}: prometheus.io/port is not --metrics_port {metrics_port}")

    # Services select the pods; one is headless, with the gRPC port as the pods serve it (its
    # clients dial the pods' addresses directly), and the docs name it.
    headless = []
    for f, svc in by_kind["Service"]:
        s = svc["spec"]
        check(subset(s.get("selector", {}), pod_labels),
              f"{f}: Service {svc['metadata']['name']} does not select the pods")
        for p in s.get("ports", []):
            target = p.get("targetPort", p["port"])
            number = cports.get(target) if isinstance(target, str) else target
            check(number in cports.values(), f"{f}: port {p.get('name')} targets {target}, "
                  "which is no container port")
        if s.get("clusterIP") == "None":
            headless.append((f, svc))
    if check(headless, "deploy/k8s: no headless Service (clusterIP: None) for client-side "
             "round robin"):
        f, svc = headless[0]
        grpc_ports = [p for p in svc["spec"]["ports"] if p.get("name") == "grpc"]
        check(grpc_ports and grpc_ports[0]["port"] == port, f"{f}: the headless Service's grpc "
              f"port should be the server's --port {port}")
        check(f"dns:///{svc['metadata']['name']}." in m["deploy_md"],
              f"docs/deploy.md does not give the dns:///{svc['metadata']['name']}.NAMESPACE... "
              "target")

    # The HPA scales this Deployment on CPU and owns its replica count; the PDB selects its
    # pods and lets a drain proceed.
    hpa_file, hpa = by_kind["HorizontalPodAutoscaler"][0]
    check(hpa.get("apiVersion") == "autoscaling/v2", f"{hpa_file}: use autoscaling/v2")
    ref = hpa["spec"]["scaleTargetRef"]
    check(ref.get("kind") == "Deployment" and ref.get("name") == name
          and ref.get("apiVersion") == "apps/v1",
          f"{hpa_file}: scaleTargetRef {ref} is not Deployment {name}")
    lo, hi = hpa["spec"].get("minReplicas", 1), hpa["spec"]["maxReplicas"]
    check(2 <= lo <= hi, f"{hpa_file}: replicas {lo}..{hi}: at least 2, for a drain or a "
          "failure to leave one serving")
    check(any(x.get("type") == "Resource" and x["resource"]["name"] == "cpu"
              for x in hpa["spec"].get("metrics", [])), f"{hpa_file}: no CPU metric")
    check("replicas" not in spec or spec["replicas"] == lo, f"{dep_file}: replicas "
          f"{spec.get('replicas')} fights the HPA (leave it out: every apply would reset it)")
    pdb_file, pdb = by_kind["PodDisruptionBudget"][0]
    check(pdb.get("apiVersion") == "policy/v1", f"{pdb_file}: use policy/v1")
    check(subset(pdb["spec"]["selector"].get("matchLabels", {}), pod_labels),
          f"{pdb_file}: the selector does not match the Deployment's pods")
    if "minAvailable" in pdb["spec"]:
        check(int(pdb["spec"]["minAvailable"]) < lo, f"{pdb_file}: minAvailable must be below "
              f"minReplicas {lo}, or no node could ever be drained")
    else:
        check(int(pdb["spec"].get("maxUnavailable", 0)) >= 1, f"{pdb_file}: maxUnavailable "
              "must be at least 1")

    return port, metrics_port


def check_tls(dep_file, pod_spec, server, flags, port, headless, m, client_flags, check):
    """A server that serves TLS (--tls_cert). kubelet's gRPC probes cannot speak TLS, and the
    server refuses plaintext, so its probes must be exec probes: the image's diffclone_client
    health, over TLS to localhost. Every file the server and the probes read lies in one
    Secret volume, a required one, whose keys docs/deploy.md's `kubectl create secret` makes.
    The name of that volume (exempt from "Secret volumes are optional")."""
    prefix = image_stage(m["dockerfile"], "server")[2]
    volumes = {v["name"]: v for v in pod_spec.get("volumes", [])}
    mounts = {vm["mountPath"].rstrip("/"): vm["name"] for vm in server.get("volumeMounts", [])}
    check(dc.last_flag(flags, "tls_key"), f"{dep_file}: --tls_cert without --tls_key")
    files = {}  # path -> who reads it
    for flag in ("tls_cert", "tls_key", "tls_client_ca"):
        if dc.last_flag(flags, flag):
            files[dc.last_flag(flags, flag)] = f"the server's --{flag}"
    mutual = dc.last_flag(flags, "tls_client_ca") is not None
    names = set()  # the probes' --tls_server_name

    for probe, service in PROBES:
        p = server.get(probe) or {}
        where = f"{dep_file}: {probe}"
        native = sorted({"grpc", "httpGet", "tcpSocket"} & p.keys())
        check(not native, f"{where} is a {native} probe; kubelet's probes have no TLS, so it "
              "should be an exec probe of diffclone_client health")
        cmd = [str(x) for x in (p.get("exec") or {}).get("command") or []]
        if not check(cmd[:2] == [f"{prefix}/bin/diffclone_client", "health"],
                     f"{where} should exec {prefix}/bin/diffclone_client health, not {cmd}"):
            continue
        pf = dc.flags_of(cmd[2:], client_flags)
        for flag, _ in pf:
            check(flag in client_flags, f"{where}: --{flag} is not a flag of diffclone_client "
                  "(diffclone_client --helpfull)")

        def value(flag, default=""):
            return dc.last_flag(pf, flag, dc.unquote_default(client_flags.get(flag, default)))

        # It asks this pod's server, on its --port.
        host, _, target_port = (value("target") or "").rpartition(":")
        check(host in ("localhost", "127.0.0.1") and target_port == str(port),
              f"{where}: --target {value('target')} should be localhost:{port}, the server's "
              "--port in this pod")
        check(value("service") == service, f"{where} should check service '{service}', got "
              f"'{value('service')}'")
        # Its call ends before kubelet gives up on it, so a slow server reads as a failure of
        # the probe, not as kubelet killing it.
        timeout = dc.parse_duration(value("timeout", "30s"))
        seconds = p.get("timeoutSeconds", 1)
        check(timeout + PROBE_MARGIN_S <= seconds, f"{where}: --timeout {timeout:g} s should be "
              f"at least {PROBE_MARGIN_S:g} s below timeoutSeconds {seconds}")
        # It verifies the server with the Secret's CA, and asks for the name on the certificate:
        # the probe dials localhost, which is not on it. That name is the headless Service's,
        # the one every certificate for these pods holds (docs/deploy.md makes it so).
        check(dc.last_flag(pf, "tls_ca"), f"{where}: no --tls_ca (the CA to verify the server "
              "with, from the Secret)")
        name = dc.last_flag(pf, "tls_server_name") or ""
        check(name in headless or any(name.startswith(h + ".") for h in headless),
              f"{where}: --tls_server_name '{name}' should be the headless Service's name "
              f"{headless}, which the certificate must hold")
        names.add(name)
        # Mutual TLS: the probe presents a certificate too, or its handshake fails.
        if mutual:
            check(dc.last_flag(pf, "tls_cert") and dc.last_flag(pf, "tls_key"),
                  f"{where}: the server asks for client certificates (--tls_client_ca), so the "
                  "probe needs --tls_cert and --tls_key")
        for flag in ("tls_ca", "tls_cert", "tls_key"):
            if dc.last_flag(pf, flag):
                files.setdefault(dc.last_flag(pf, flag), f"{probe}'s --{flag}")

    for name in sorted(names - {""}):
        check(f"DNS:{name}" in m["deploy_md"], f"docs/deploy.md: the certificate it makes "
              f"should hold DNS:{name}, the probes' --tls_server_name")

    # One Secret volume holds them all, and the pod does not start without it: a TLS server
    # without its certificate cannot serve.
    mount = mount_of(dc.last_flag(flags, "tls_cert"), mounts)
    volume = volumes.get(mounts.get(mount)) or {}
    if not check("secret" in volume, f"{dep_file}: --tls_cert {dc.last_flag(flags, 'tls_cert')} "
                 "is on no Secret volume of the server"):
        return None
    for path, who in files.items():
        check(mount_of(path, mounts) == mount, f"{dep_file}: {who} {path} is not under the "
              f"TLS Secret's mountPath {mount}")
    check(volume["secret"].get("optional") is not True, f"{dep_file}: Secret volume "
          f"{volume['name']} is optional: a TLS pod must not start without its certificate")
    secret = volume["secret"].get("secretName")
    keys = {os.path.relpath(p, mount) for p in files if mount_of(p, mounts) == mount}
    check(any(keys <= made for made in secret_keys(m["deploy_md"], secret)),
          f"docs/deploy.md: no `kubectl create secret generic {secret}` makes the keys "
          f"{sorted(keys)} that {dep_file} reads")
    return volume["name"]


def mutations():
    """(what, change) pairs; each change breaks one agreement that check_all must catch."""
    def server(m):
        dep = next(d for ds in m["k8s"].values() for d in ds if d.get("kind") == "Deployment")
        return dep, dep["spec"]["template"]["spec"]["containers"][0]

    def set_arg(m, flag, value):
        c = server(m)[1]
        c["args"] = [a for a in c["args"] if not str(a).startswith(f"--{flag}=")] + \
            [f"--{flag}={value}"]

    def svc(m):
        return next(d for ds in m["k8s"].values() for d in ds
                    if d.get("kind") == "Service" and d["spec"].get("clusterIP") == "None")

    def hpa(m):
        return next(d for ds in m["k8s"].values() for d in ds
                    if d.get("kind") == "HorizontalPodAutoscaler")

    def pdb(m):
        return next(d for ds in m["k8s"].values() for d in ds
                    if d.get("kind") == "PodDisruptionBudget")

    # The TLS components' patches: their operations, the value of one, a probe's command.
    def ops(m, comp="tls"):
        return next(ds[0] for f, ds in m["components"][comp].items()
                    if f != "kustomization.yaml")

    def op(m, path_end, comp="tls"):
        return next(o for o in ops(m, comp) if o["path"].endswith(path_end))

    def drop_op(m, path_end, comp="tls", value=None):
        ops(m, comp)[:] = [o for o in ops(m, comp) if not (
            o["path"].endswith(path_end) and (value is None or str(o["value"]).startswith(value)))]

    def probe_flag(m, probe, flag, value=None):
        """Sets (or, value None, drops) --flag in the tls component's `probe` command."""
        cmd = op(m, "/" + probe)["value"]["exec"]["command"]
        cmd[:] = [a for a in cmd if not a.startswith(f"--{flag}=")] + \
            ([f"--{flag}={value}"] if value is not None else [])

    def tls_arg(m, old, new):
        o = next(o for o in ops(m) if str(o.get("value", "")).startswith(old))
        o["value"] = o["value"].replace(old, new)

    return [
        ("containerPort", lambda m: server(m)[1]["ports"][0].update(containerPort=50052)),
        ("--port in args", lambda m: set_arg(m, "port", 50052)),
        ("--metrics_port in args", lambda m: set_arg(m, "metrics_port", 9100)),
        ("readiness port", lambda m: server(m)[1]["readinessProbe"]["grpc"].update(port=50052)),
        ("readiness service", lambda m: server(m)[1]["readinessProbe"]["grpc"].update(
            service="diffclone.v1.Polcy")),
        ("no liveness", lambda m: server(m)[1].pop("livenessProbe")),
        ("unknown flag", lambda m: set_arg(m, "no_such_flag", 1)),
        ("long grace", lambda m: set_arg(m, "grace_period", "60s")),
        ("short termination", lambda m: server(m)[0]["spec"]["template"]["spec"].update(
            terminationGracePeriodSeconds=10)),
        ("not headless", lambda m: svc(m)["spec"].pop("clusterIP")),
        ("service selector", lambda m: svc(m)["spec"]["selector"].update(
            {"app.kubernetes.io/name": "other"})),
        ("headless port", lambda m: svc(m)["spec"]["ports"][0].update(port=80)),
        ("hpa target", lambda m: hpa(m)["spec"]["scaleTargetRef"].update(name="other")),
        ("pdb selector", lambda m: pdb(m)["spec"]["selector"]["matchLabels"].update(
            {"app.kubernetes.io/component": "other"})),
        ("replicas", lambda m: server(m)[0]["spec"].update(replicas=5)),
        ("threads", lambda m: set_arg(m, "threads", 16)),
        ("namespace", lambda m: server(m)[0]["metadata"].update(namespace="default")),
        ("compose port", lambda m: m["compose"]["services"]["server"].update(
            ports=["50051:50052", "9090:9090"])),
        ("compose eval server", lambda m: m["compose"]["services"]["eval"].update(
            command=[str(x).replace("server:50051", "server:50052")
                     for x in m["compose"]["services"]["eval"]["command"]])),
        ("prometheus target", lambda m: m["prometheus"]["scrape_configs"][0]["static_configs"][0]
         .update(targets=["server:9100"])),
        ("EXPOSE", lambda m: m["dockerfile"].instructions.append(
            (m["dockerfile"].final_stage, "EXPOSE", "8080"))),
        ("server not the default target", lambda m: (
            m["dockerfile"].stages.append(("debian:12-slim", "debug")),
            m["dockerfile"].instructions.append((m["dockerfile"].final_stage, "FROM",
                                                 "debian:12-slim AS debug")))),
        ("compose eval from the server's stage", lambda m: m["compose"]["services"]["eval"]
         ["build"].update(target="server")),
        ("compose one image name", lambda m: m["compose"]["services"]["eval"].update(
            image=m["compose"]["services"]["server"]["image"])),
        ("k8s simulation image", lambda m: (
            server(m)[1].update(image="diffclone-sim:latest"),
            m["k8s"]["kustomization.yaml"][0]["images"].append({"name": "diffclone-sim"}))),
        ("HEALTHCHECK port", lambda m: m["dockerfile"].instructions.append(
            (m["dockerfile"].final_stage, "HEALTHCHECK",
             'CMD ["/opt/diffclone/bin/diffclone_client", "health", "--target", '
             '"localhost:50052"]'))),
        # The TLS components.
        ("no tls component", lambda m: m["components"].pop("tls")),
        ("tls commented out", lambda m: m.update(kustomization_text=m["kustomization_text"]
                                                  .replace("#   - tls", "#   - tsl"))),
        ("tls patch path", lambda m: op(m, "/readinessProbe").update(
            path="/spec/template/spec/containers/0/readinesProbe")),
        ("tls patch target", lambda m: m["components"]["tls"]["kustomization.yaml"][0]
         ["patches"][0]["target"].update(name="diffclone-server")),
        ("tls server flag", lambda m: tls_arg(m, "--tls_cert=", "--tls_certificate=")),
        ("tls no server key", lambda m: drop_op(m, "/args/-", value="--tls_key=")),
        ("tls cert off the Secret", lambda m: tls_arg(m, "--tls_cert=/etc/diffclone/tls/",
                                                      "--tls_cert=/etc/ssl/private/")),
        ("tls Secret optional", lambda m: drop_op(m, "/secret/optional")),
        ("tls wrong volume", lambda m: op(m, "/secret/optional").update(
            path="/spec/template/spec/volumes/3/secret/optional")),
        ("tls gRPC probe left", lambda m: drop_op(m, "/livenessProbe")),
        ("tls probe port", lambda m: probe_flag(m, "readinessProbe", "target",
                                                "localhost:50052")),
        ("tls probe remote", lambda m: probe_flag(m, "startupProbe", "target",
                                                  "diffclone-headless:50051")),
        ("tls probe flag", lambda m: probe_flag(m, "livenessProbe", "ca_cert", "/x")),
        ("tls probe timeout", lambda m: probe_flag(m, "readinessProbe", "timeout", "3s")),
        ("tls probe no timeout", lambda m: probe_flag(m, "livenessProbe", "timeout")),
        ("tls probe no CA", lambda m: probe_flag(m, "readinessProbe", "tls_ca")),
        ("tls probe CA path", lambda m: probe_flag(m, "startupProbe", "tls_ca",
                                                   "/etc/ssl/certs/ca.crt")),
        ("tls probe Secret key", lambda m: probe_flag(m, "startupProbe", "tls_ca",
                                                      "/etc/diffclone/tls/ca.pem")),
        ("tls probe no name", lambda m: probe_flag(m, "livenessProbe", "tls_server_name")),
        ("tls probe name", lambda m: probe_flag(m, "readinessProbe", "tls_server_name",
                                                "diffclone")),
        ("tls liveness service", lambda m: probe_flag(m, "livenessProbe", "service")),
        ("tls readiness service", lambda m: probe_flag(m, "readinessProbe", "service", "")),
        ("tls docs Secret keys", lambda m: m.update(deploy_md=m["deploy_md"].replace(
            "--from-file=ca.crt=", "--from-file=ca.pem="))),
        ("tls docs certificate name", lambda m: m.update(deploy_md=m["deploy_md"].replace(
            "DNS:diffclone-headless", "DNS:policy"))),
        ("mtls probe without certificate", lambda m: drop_op(
            m, "/readinessProbe/exec/command/-", "mtls", value="--tls_cert=")),
        ("mtls client CA key", lambda m: op(m, "/args/-", "mtls").update(
            value="--tls_client_ca=/etc/diffclone/tls/clients.crt")),
        ("mtls without tls", lambda m: m["components"]["mtls"]["kustomization.yaml"][0]
         .pop("components")),
    ]


def main():
    src, build = (os.path.abspath(a) for a in sys.argv[1:3])
    programs = (dc.helpfull(os.path.join(build, "server", "diffclone_server")),
                dc.helpfull(os.path.join(build, "client", "diffclone_client")),
                dc.helpfull(os.path.join(build, "sim_client", "diffclone_sim")))
    for name, flags in zip(("diffclone_server", "diffclone_client", "diffclone_sim"), programs):
        if not flags:
            print(f"FAIL: no flags parsed from {name} --helpfull")
            return 1
    manifests = load(src)
    errors = check_all(manifests, programs)
    for e in errors:
        print(f"FAIL: {e}")
    if errors:
        return 1
    print(f"manifests_test: {sum(len(d) for d in manifests['k8s'].values())} Kubernetes "
          f"documents (alone, and with each of the components {sorted(manifests['components'])}),"
          " compose.yaml, prometheus.yml and the Dockerfile agree with the programs")
    uncaught = []
    for what, change in mutations():
        broken = copy.deepcopy(manifests)
        change(broken)
        found = check_all(broken, programs)
        print(f"  broken '{what}': {found[0] if found else 'NOT CAUGHT'}")
        if not found:
            uncaught.append(what)
    if uncaught:
        print(f"FAIL: the checks missed these breakages: {uncaught}")
        return 1
    print(f"manifests_test: all {len(mutations())} breakages caught")
    # Where kubectl is installed (CI has none), the kustomization must also build, alone and
    # with each component, and build what deploy_common.kustomize builds (so the checks above
    # saw what kubectl applies).
    if shutil.which("kubectl"):
        failed = False
        for components in [[]] + [[c] for c in sorted(manifests["components"])]:
            for route in ("edit", "own") if components else ("edit",):
                what, error = kubectl_differs(src, components, route)
                print(f"{'FAIL' if error else 'manifests_test'}: {what}"
                      f"{': ' + error if error else ' builds what deploy_common builds'}")
                failed |= bool(error)
        if failed:
            return 1
    return 0


def kubectl_differs(src, components, route):
    """(what was built, None or what went wrong): `kubectl kustomize` of deploy/k8s with
    `components` as docs/deploy.md adds them, against deploy_common.kustomize. route "edit":
    a copy of deploy/k8s with the components added to its kustomization.yaml; "own": a
    kustomization of one's own outside the checkout, naming deploy/k8s and the components."""
    k8s = os.path.join(src, "deploy", "k8s")
    with tempfile.TemporaryDirectory() as tmp:
        if route == "edit":
            folder = os.path.join(tmp, "k8s")
            shutil.copytree(k8s, folder)
            path = os.path.join(folder, "kustomization.yaml")
            kust = yaml.safe_load(open(path))
            kust["components"] = kust.get("components", []) + components
            yaml.safe_dump(kust, open(path, "w"))
        else:
            folder = os.path.join(tmp, "own")
            os.makedirs(folder)
            rel = os.path.relpath(k8s, folder)
            yaml.safe_dump({"apiVersion": "kustomize.config.k8s.io/v1beta1",
                            "kind": "Kustomization", "resources": [rel],
                            "components": [os.path.join(rel, c) for c in components]},
                           open(os.path.join(folder, "kustomization.yaml"), "w"))
        k = subprocess.run(["kubectl", "kustomize", folder], capture_output=True, text=True,
                           timeout=60)
    what = "kubectl kustomize deploy/k8s" + (f" + {components} ({route})" if components else "")
    if k.returncode != 0:
        return what, k.stderr.strip()

    def by_name(docs):
        return {(d.get("kind"), (d.get("metadata") or {}).get("name")): d for d in docs}

    theirs = by_name(d for d in yaml.safe_load_all(k.stdout) if d)
    ours = by_name(dc.kustomize(k8s, components=components))
    differ = sorted(str(key) for key in theirs.keys() | ours.keys()
                    if theirs.get(key) != ours.get(key))
    return what, f"differs from deploy_common.kustomize in {differ}" if differ else None


if __name__ == "__main__":
    sys.exit(main())
