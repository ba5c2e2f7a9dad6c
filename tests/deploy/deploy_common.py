"""What the deployment tests share: the programs' flags (from their --helpfull), the Dockerfile's
instructions, absl durations, and flags in argument lists. Standard library only."""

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
    line continuations and exec-form (JSON) arguments."""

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

    def all(self, word, stage=None):
        return [text for s, w, text in self.instructions
                if w == word and (stage is None or s == stage)]

    def last(self, word, stage=None):
        found = self.all(word, stage)
        return found[-1] if found else None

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

    def healthcheck(self):
        """(options {name: value}, command list) of the final stage's HEALTHCHECK CMD."""
        text = self.last("HEALTHCHECK", self.final_stage)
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
        """ENV of a stage as {name: value} ($NAME references left as they are)."""
        stage = self.final_stage if stage is None else stage
        env = {}
        for text in self.all("ENV", stage):
            words = shlex.split(text)
            if len(words) == 2 and "=" not in words[0]:
                env[words[0]] = words[1]
                continue
            for w in words:
                k, _, v = w.partition("=")
                env[k] = v
        return env

    def image_prefix(self):
        """The PREFIX the build stage passes to deploy/docker/stage.sh."""
        for _, word, text in self.instructions:
            m = re.search(r"deploy/docker/stage\.sh\s+(\S+)", text) if word == "RUN" else None
            if m:
                return m.group(1)
        return None

    def copies_from(self, stage_name):
        """(source, destination) of the final stage's COPY --from=stage_name instructions."""
        pairs = []
        for text in self.all("COPY", self.final_stage):
            words = shlex.split(text)
            opts = [w for w in words if w.startswith("--")]
            paths = [w for w in words if not w.startswith("--")]
            if f"--from={stage_name}" in opts and len(paths) == 2:
                pairs.append((paths[0], paths[1]))
        return pairs

    def exposed_ports(self):
        ports = set()
        for text in self.all("EXPOSE", self.final_stage):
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
