"""What the deployment tests share: the programs' flags (from their --helpfull), the Dockerfile's
instructions, absl durations, flags in argument lists, and the part of kustomize the Kubernetes
manifests use (JSON 6902 patches, components), so the tests need no kubectl. Standard library
only (PyYAML for kustomize's files, when they are read from disk)."""

import copy
import json
import os
import re
import shlex
import subprocess


def helpfull(binary):
    """{flag name: default as printed} from an absl program's --helpfull (which exits 1)."""
    proc = subprocess.run([binary, "--helpfull"], capture_output=True, text=True, timeout=60)
    text = proc.stdout + proc.stderr
    if "Flags from" not in text:
        raise RuntimeError(f"{binary} --helpfull printed no flags (exit {proc.returncode}):\n"
                           f"{text[-2000:]}")
    flags = {}
    name, block = None, []

    def finish():
        if name is not None:
            joined = " ".join(s.strip() for s in block)
            m = re.search(r"default: (.*);$", joined)
            flags[name] = m.group(1) if m else ""

    for line in text.splitlines():
        m = re.match(r"^    --([A-Za-z0-9_]+) \(", line)
        if m:
            finish()
            name, block = m.group(1), [line]
        elif name is not None and line.startswith("      "):
            block.append(line)
        else:
            finish()
            name, block = None, []
    finish()
    return flags


def unquote_default(value):
    return value[1:-1] if len(value) >= 2 and value[0] == value[-1] == '"' else value


def parse_duration(text):
    """Seconds of an absl duration ("20s", "1m30s", "500ms", "1.5s") or a plain number."""
    text = str(text).strip()
    if re.fullmatch(r"\d+(\.\d+)?", text):
        return float(text)
    units = {"h": 3600.0, "m": 60.0, "s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
    parts = re.findall(r"(\d+(?:\.\d+)?)(ms|us|ns|h|m|s)", text)
    if not parts or "".join(n + u for n, u in parts) != text:
        raise ValueError(f"not a duration: {text!r}")
    return sum(float(n) * units[u] for n, u in parts)


def flags_of(args, known):
    """[(name, value)] of the --flags in an argument list, in order. `known` ({name: default})
    tells a boolean flag (default true/false), which takes no separate value. Unknown flags
    come back too (the caller reports them); positional words are skipped."""
    out = []
    i = 0
    while i < len(args):
        arg = str(args[i])
        i += 1
        if not arg.startswith("-") or arg in ("-", "--"):
            continue
        body = arg.lstrip("-")
        if "=" in body:
            name, value = body.split("=", 1)
        else:
            name = body
            if known.get(name) in ("true", "false"):
                value = "true"
            elif name.startswith("no") and known.get(name[2:]) in ("true", "false"):
                name, value = name[2:], "false"
            elif i < len(args):
                value = str(args[i])
                i += 1
            else:
                value = None
        out.append((name, value))
    return out


def last_flag(flags, name, default=None):
    value = default
    for n, v in flags:
        if n == name:
            value = v
    return value


class Dockerfile:
    """The instructions of a Dockerfile: [(stage index, INSTRUCTION, text)]. Handles comments,
    line continuations and exec-form (JSON) arguments. A stage's settings (ENV, USER, WORKDIR,
    ENTRYPOINT, CMD, HEALTHCHECK, EXPOSE) include those of the stages it is built FROM, as
    Docker's are."""

    def __init__(self, path):
        self.path = path
        self.instructions = []
        self.stages = []  # (base image, stage name)
        logical, pending = [], ""
        with open(path) as f:
            for raw in f:
                line = raw.rstrip("\n")
                if not pending and (not line.strip() or line.lstrip().startswith("#")):
                    continue
                if pending and line.lstrip().startswith("#"):
                    continue
                if line.endswith("\\"):
                    pending += line[:-1] + " "
                    continue
                logical.append(pending + line)
                pending = ""
        if pending:
            logical.append(pending)
        for line in logical:
            word, _, rest = line.strip().partition(" ")
            word = word.upper()
            rest = rest.strip()
            if word == "FROM":
                m = re.match(r"(\S+)(?:\s+AS\s+(\S+))?", rest, re.IGNORECASE)
                self.stages.append((m.group(1), m.group(2)))
            self.instructions.append((len(self.stages) - 1, word, rest))

    def stage(self, name):
        """The index of the stage named `name` (FROM ... AS name), or None."""
        return next((i for i, (_, n) in enumerate(self.stages) if n == name), None)

    def lineage(self, stage):
        """[stage, the stage it is built FROM, ...]: the stages whose settings it has."""
        chain = [stage]
        while True:
            parent = self.stage(self.stages[chain[-1]][0])
            if parent is None or parent in chain or parent >= chain[-1]:
                return chain
            chain.append(parent)

    def base_image(self, stage):
        """The image (not a stage) a stage is built on, through the stages it is FROM."""
        return self.stages[self.lineage(stage)[-1]][0]

    def all(self, word, stage=None):
        return [text for s, w, text in self.instructions
                if w == word and (stage is None or s == stage)]

    def last(self, word, stage=None):
        """The last `word` instruction of a stage or, failing that, of the stages it is built
        FROM (None: of the whole file)."""
        for s in [None] if stage is None else self.lineage(stage):
            found = self.all(word, s)
            if found:
                return found[-1]
        return None

    @property
    def final_stage(self):
        return len(self.stages) - 1

    @staticmethod
    def exec_form(text):
        """The argument list of an exec-form instruction (a JSON array); None for shell form."""
        text = text.strip()
        if not text.startswith("["):
            return None
        return json.loads(text)

    def healthcheck(self, stage=None):
        """(options {name: value}, command list) of a stage's HEALTHCHECK CMD (the final
        stage's by default)."""
        text = self.last("HEALTHCHECK", self.final_stage if stage is None else stage)
        if text is None:
            return None
        options = {}
        while text.startswith("--"):
            opt, _, text = text.partition(" ")
            key, _, value = opt[2:].partition("=")
            options[key] = value
            text = text.strip()
        if not text.upper().startswith("CMD"):
            raise ValueError(f"HEALTHCHECK without CMD: {text}")
        cmd = text[3:].strip()
        as_list = self.exec_form(cmd)
        return options, as_list if as_list is not None else ["/bin/sh", "-c", cmd]

    def env(self, stage=None):
        """ENV of a stage, with the stages it is built FROM, as {name: value} ($NAME references
        left as they are)."""
        stage = self.final_stage if stage is None else stage
        env = {}
        for s in reversed(self.lineage(stage)):
            for text in self.all("ENV", s):
                words = shlex.split(text)
                if len(words) == 2 and "=" not in words[0]:
                    env[words[0]] = words[1]
                    continue
                for w in words:
                    k, _, v = w.partition("=")
                    env[k] = v
        return env

    def image_prefix(self):
        """The PREFIX the build stage passes to deploy/docker/stage.sh (the staging folder,
        holding one folder per image)."""
        for _, word, text in self.instructions:
            m = re.search(r"deploy/docker/stage\.sh\s+(\S+)", text) if word == "RUN" else None
            if m:
                return m.group(1)
        return None

    def copies_from(self, stage_name, stage=None):
        """(source, destination) of a stage's (the final one's by default) COPY
        --from=stage_name instructions, with those of the stages it is built FROM."""
        stage = self.final_stage if stage is None else stage
        pairs = []
        for s in reversed(self.lineage(stage)):
            for text in self.all("COPY", s):
                words = shlex.split(text)
                opts = [w for w in words if w.startswith("--")]
                paths = [w for w in words if not w.startswith("--")]
                if f"--from={stage_name}" in opts and len(paths) == 2:
                    pairs.append((paths[0], paths[1]))
        return pairs

    def image_root(self, stage=None):
        """(component, folder): the stage's copy of the build stage's PREFIX/component (what
        stage.sh staged for that image), and where in the image it lies; None if none."""
        prefix = self.image_prefix()
        build = self.stages[0][1]
        for source, dest in self.copies_from(build, stage):
            rest = source[len(prefix):] if prefix and source.startswith(prefix + "/") else ""
            if re.fullmatch(r"/[\w.-]+/?", rest):
                return rest.strip("/"), dest.rstrip("/")
        return None

    def exposed_ports(self, stage=None):
        ports = set()
        stage = self.final_stage if stage is None else stage
        for s in self.lineage(stage):
            for text in self.all("EXPOSE", s):
                for w in text.split():
                    ports.add(int(w.split("/")[0]))
        return ports


def ports_of_service_args(flags, defaults):
    """(grpc port, metrics port) the server listens on with these flags."""
    port = int(last_flag(flags, "port", unquote_default(defaults["port"])))
    metrics = int(last_flag(flags, "metrics_port", unquote_default(defaults["metrics_port"])))
    return port, metrics


def dockerignore_excludes(source_dir, path):
    """Whether .dockerignore leaves `path` (relative) out of the build context. The subset of
    Docker's rules this repository uses: patterns relative to the root, `**/` prefixes,
    folders (a trailing /), `!` exceptions."""
    import fnmatch
    excluded = False
    ignore = os.path.join(source_dir, ".dockerignore")
    if not os.path.exists(ignore):
        return False
    for line in open(ignore):
        pattern = line.strip()
        if not pattern or pattern.startswith("#"):
            continue
        negate = pattern.startswith("!")
        pattern = pattern.lstrip("!").strip("/")
        parts = path.split("/")
        candidates = ["/".join(parts[:i]) for i in range(1, len(parts) + 1)]
        hit = False
        for c in candidates:
            if fnmatch.fnmatchcase(c, pattern):
                hit = True
            if pattern.startswith("**/"):
                tail = pattern[3:]
                if any(fnmatch.fnmatchcase("/".join(c.split("/")[j:]), tail)
                       for j in range(len(c.split("/")))):
                    hit = True
        if hit:
            excluded = not negate
    return excluded


def json_pointer(path):
    """The tokens of a JSON pointer (RFC 6901): "/a/b~1c" -> ["a", "b/c"]."""
    if path == "":
        return []
    if not path.startswith("/"):
        raise ValueError(f"not a JSON pointer: {path!r}")
    return [t.replace("~1", "/").replace("~0", "~") for t in path[1:].split("/")]


def _array_index(token, size, path, end_ok=False):
    # RFC 6901: decimal digits without leading zeros; RFC 6902 lets "add" insert at the end.
    if not re.fullmatch(r"0|[1-9][0-9]*", token) or int(token) > size - (not end_ok):
        raise IndexError(f"{path}: no element {token!r} in an array of {size}")
    return int(token)


def apply_json6902(doc, ops):
    """A copy of doc with a JSON patch (RFC 6902) applied: its add, replace and remove
    operations. Other operations, and paths that do not exist (replace and remove need their
    target, add its parent), are errors, as they are to kustomize."""
    doc = copy.deepcopy(doc)
    if not isinstance(ops, list):
        raise ValueError(f"a JSON 6902 patch is a list of operations, not {type(ops).__name__}")
    for op in ops:
        kind, path = op.get("op"), op.get("path")
        if kind not in ("add", "replace", "remove") or not isinstance(path, str):
            raise ValueError(f"unsupported operation {op} (add, replace and remove only)")
        if kind != "remove" and "value" not in op:
            raise ValueError(f"{kind} {path} has no value")
        value = copy.deepcopy(op.get("value"))
        tokens = json_pointer(path)
        if not tokens:
            if kind == "remove":
                raise ValueError("cannot remove the whole document")
            doc = value
            continue
        parent = doc
        for i, token in enumerate(tokens[:-1]):
            where = "/" + "/".join(tokens[:i + 1])
            if isinstance(parent, list):
                parent = parent[_array_index(token, len(parent), where)]
            elif isinstance(parent, dict) and token in parent:
                parent = parent[token]
            else:
                raise KeyError(f"{kind} {path}: {where} does not exist")
        last = tokens[-1]
        if isinstance(parent, list):
            if kind == "add" and last == "-":
                parent.append(value)
                continue
            index = _array_index(last, len(parent), path, end_ok=kind == "add")
            if kind == "add":
                parent.insert(index, value)
            elif kind == "replace":
                parent[index] = value
            else:
                del parent[index]
        elif isinstance(parent, dict):
            if kind != "add" and last not in parent:
                raise KeyError(f"{kind} {path}: {last!r} does not exist")
            if kind == "remove":
                del parent[last]
            else:
                parent[last] = value
        else:
            raise KeyError(f"{kind} {path}: the parent is a {type(parent).__name__}")
    return doc


def read_yaml_documents(path):
    import yaml
    with open(path) as f:
        return [d for d in yaml.safe_load_all(f) if d is not None]


# The kustomization fields kustomize() implements. A kustomization with any other field is an
# error, so it cannot silently render differently from kubectl's.
KUSTOMIZE_FIELDS = {"apiVersion", "kind", "resources", "components", "patches", "images"}


def kustomize(directory, read=read_yaml_documents, components=()):
    """The documents `kubectl kustomize DIRECTORY` builds, with `components` added to the end of
    its kustomization's list (as a user who adds `components: [tls]` does). The subset of
    kustomize that deploy/k8s uses: resources (YAML files, and folders with a
    kustomization.yaml), components (kind: Component), patches of JSON 6902 operations (a file
    or inline) whose target is a kind and a name, and images. read(path) gives a file's
    documents; paths are joined to `directory` as they are given, and normalized."""
    kust = _kustomization(directory, read, "Kustomization")
    kust = dict(kust, components=list(kust.get("components", [])) + list(components))
    return _accumulate(directory, kust, [], read)


def _kustomization(directory, read, kind):
    where = os.path.join(directory, "kustomization.yaml")
    docs = read(where)
    if len(docs) != 1 or not isinstance(docs[0], dict):
        raise ValueError(f"{where}: not one kustomization document")
    k = docs[0]
    if k.get("kind", "Kustomization") != kind:
        raise ValueError(f"{where}: a {k.get('kind', 'Kustomization')}, where a {kind} belongs")
    unknown = set(k) - KUSTOMIZE_FIELDS
    if unknown:
        raise ValueError(f"{where}: {sorted(unknown)} is more than deploy_common.kustomize "
                         "implements")
    return k


def _accumulate(directory, kust, docs, read):
    # kustomize's order: the resources, then each component applied to what is there so far,
    # then this kustomization's own patches, then its images.
    docs = list(docs)
    for res in kust.get("resources", []):
        path = os.path.normpath(os.path.join(directory, res))
        if res.endswith((".yaml", ".yml")):
            docs += copy.deepcopy(read(path))
        else:
            docs += _accumulate(path, _kustomization(path, read, "Kustomization"), [], read)
    for comp in kust.get("components", []):
        path = os.path.normpath(os.path.join(directory, comp))
        docs = _accumulate(path, _kustomization(path, read, "Component"), docs, read)
    for patch in kust.get("patches", []):
        docs = _patch(directory, patch, docs, read)
    for image in kust.get("images", []):
        for d in docs:
            _set_image(d, image)
    return docs


def _patch(directory, patch, docs, read):
    if set(patch) - {"path", "patch", "target"} or ("path" in patch) == ("patch" in patch):
        raise ValueError(f"{directory}: patch {patch}: give `path` or `patch`, and `target`")
    target = patch.get("target") or {}
    if set(target) - {"kind", "name"} or not target:
        raise ValueError(f"{directory}: patch target {target}: kind and name only")
    if "path" in patch:
        ops = read(os.path.normpath(os.path.join(directory, patch["path"])))
        ops = ops[0] if len(ops) == 1 else ops
    else:
        import yaml
        ops = yaml.safe_load(patch["patch"])
    out, hit = [], False
    for d in docs:
        meta = d.get("metadata") or {}
        if all(d.get("kind") == v if k == "kind" else meta.get("name") == v
               for k, v in target.items()):
            d, hit = apply_json6902(d, ops), True
        out.append(d)
    if not hit:
        raise ValueError(f"{directory}: patch target {target} matches no resource")
    return out


def _set_image(node, image):
    """kustomize's images transformer: every container image named image["name"] gets its
    newName, newTag or digest."""
    if set(image) - {"name", "newName", "newTag", "digest"}:
        raise ValueError(f"images: {image}: name, newName, newTag and digest only")
    if isinstance(node, list):
        for x in node:
            _set_image(x, image)
        return
    if not isinstance(node, dict):
        return
    for key in ("containers", "initContainers"):
        for c in node.get(key) or []:
            name, tag = str(c.get("image", "")), ""
            if "@" in name:
                name, tag = name.split("@", 1)
                tag = "@" + tag
            elif name.rfind(":") > name.rfind("/"):
                name, tag = name[:name.rfind(":")], name[name.rfind(":"):]
            if name != image["name"]:
                continue
            name = image.get("newName", name)
            if "digest" in image:
                tag = "@" + image["digest"]
            elif "newTag" in image:
                tag = ":" + str(image["newTag"])
            c["image"] = name + tag
    for key, value in node.items():
        if key not in ("containers", "initContainers"):
            _set_image(value, image)
