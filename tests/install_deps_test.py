"""Everything the project imports or finds is installed by scripts/install_deps.sh.

CI runs on the machine the work was done on, so a package installed there by hand hides a
missing install step (python3-matplotlib once did). This test asks dpkg which Debian package
provides each third-party Python module the repository imports, and each CMake package
configuration the build found, and fails unless that package is one install_deps.sh names or
one they depend on. It reads only the local dpkg database: no network.

Usage: install_deps_test.py SOURCE_DIR BINARY_DIR
"""
import ast
import importlib.util
import os
import re
import subprocess
import sys
import unittest

SOURCE_DIR = os.path.abspath(sys.argv[1]) if len(sys.argv) > 1 else ""
BINARY_DIR = os.path.abspath(sys.argv[2]) if len(sys.argv) > 2 else ""
# Trees of generated or third-party files, not the project's own sources.
SKIPPED_DIRS = {".git", "node_modules", "__pycache__"}


def listed_packages(script):
    """The names in install_deps.sh's `packages=( ... )` array."""
    with open(script) as f:
        text = f.read()
    m = re.search(r"^packages=\((.*?)^\)", text, re.S | re.M)
    if not m:
        raise AssertionError(f"{script}: no packages=( ... ) array")
    body = "\n".join(line.split("#", 1)[0] for line in m.group(1).splitlines())
    return set(body.split())


def installed_packages():
    """{installed package: (Depends + Pre-Depends, Provides)}, from one dpkg-query."""
    out = subprocess.run(
        ["dpkg-query", "-W",
         "-f=${db:Status-Abbrev}\t${Package}\t${Depends}, ${Pre-Depends}\t${Provides}\n"],
        capture_output=True, text=True, check=True).stdout
    packages = {}
    for line in out.splitlines():
        status, package, depends, provides = (line.split("\t") + ["", "", ""])[:4]
        if status.startswith("ii"):
            packages[package] = (depends, provides)
    return packages


def package_names(field):
    """[[alternatives] per clause] of a Depends-style field, without versions or arches."""
    clauses = []
    for clause in field.split(","):
        names = [re.sub(r"\(.*?\)|\[.*?\]|<.*?>", "", alt).strip().split(":")[0]
                 for alt in clause.split("|")]
        names = [n for n in names if n]
        if names:
            clauses.append(names)
    return clauses


def dependency_closure(roots, installed):
    """The installed packages that `roots` bring in through Depends and Pre-Depends (every
    installed alternative, and whatever installed package provides a virtual name)."""
    providers = {}
    for package, (_, provides) in installed.items():
        for clause in package_names(provides):
            for name in clause:
                providers.setdefault(name, set()).add(package)
    seen, todo = set(), list(roots)
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        if p in installed:
            for clause in package_names(installed[p][0]):
                todo.extend(clause)
        todo.extend(providers.get(p, ()))
    return seen


def owning_packages(path):
    """The Debian packages that installed `path` ([] when none owns it). A file has one; a
    directory such as /usr/include (CMake's *_INCLUDE_DIR entries) is shared by many, and dpkg
    lists them in no fixed order."""
    real = os.path.realpath(path)
    for candidate in (path, real):
        out = subprocess.run(["dpkg-query", "-S", candidate], capture_output=True, text=True)
        if out.returncode == 0:
            owners = []
            for line in out.stdout.splitlines():  # "pkg:arch, pkg2: /path"
                names, _, where = line.rpartition(": ")
                if where.strip() == candidate:
                    owners += [n.strip().split(":")[0] for n in names.split(",") if n.strip()]
            return owners
    return []


def project_python_files():
    for root, dirs, files in os.walk(SOURCE_DIR):
        dirs[:] = [d for d in dirs if d not in SKIPPED_DIRS and not d.startswith("build")]
        for f in files:
            if f.endswith(".py"):
                yield os.path.join(root, f)


def third_party_imports():
    """{top-level module: first file importing it} for modules outside the stdlib and the
    repository itself."""
    local = set()
    for path in project_python_files():
        local.add(os.path.splitext(os.path.basename(path))[0])
        local.add(os.path.basename(os.path.dirname(path)))
    found = {}
    for path in project_python_files():
        with open(path) as f:
            tree = ast.parse(f.read(), path)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top in sys.stdlib_module_names or top in local:
                    continue
                found.setdefault(top, os.path.relpath(path, SOURCE_DIR))
    return found


def cmake_package_dirs():
    """{cache entry: directory} for the <Package>_DIR entries the build's CMake found."""
    cache = os.path.join(BINARY_DIR, "CMakeCache.txt")
    dirs = {}
    with open(cache) as f:
        for line in f:
            m = re.match(r"^(\w+_DIR):PATH=(/.+)$", line.strip())
            if m and os.path.isdir(m.group(2)) and not m.group(2).startswith(BINARY_DIR):
                dirs[m.group(1)] = m.group(2)
    return dirs


class InstallDepsTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.listed = listed_packages(os.path.join(SOURCE_DIR, "scripts", "install_deps.sh"))
        cls.installed = installed_packages()
        cls.closure = dependency_closure(cls.listed, cls.installed)

    def assert_installed_by_script(self, packages, what):
        self.assertTrue(packages, f"{what}: no Debian package owns it (installed by hand?)")
        self.assertTrue(any(p in self.closure for p in packages),
                        f"{what} comes from the Debian package {' or '.join(packages)}, which "
                        f"scripts/install_deps.sh neither installs nor depends on: add it there")

    def test_every_listed_package_is_installed(self):
        missing = sorted(p for p in self.listed if p not in self.installed)
        self.assertEqual(missing, [], "scripts/install_deps.sh has not been run?")

    def test_python_imports_come_from_listed_packages(self):
        imports = third_party_imports()
        self.assertIn("torch", imports)  # The scan itself works.
        for module, where in sorted(imports.items()):
            with self.subTest(module=module):
                spec = importlib.util.find_spec(module)
                self.assertIsNotNone(spec, f"{where} imports {module}, which is not installed")
                origin = spec.origin if spec.origin not in (None, "namespace") else \
                    next(iter(spec.submodule_search_locations))
                self.assert_installed_by_script(owning_packages(origin),
                                                f"{where} imports {module} ({origin})")

    def test_cmake_packages_come_from_listed_packages(self):
        dirs = cmake_package_dirs()
        self.assertIn("absl_DIR", dirs)  # The scan itself works.
        for entry, path in sorted(dirs.items()):
            with self.subTest(entry=entry):
                self.assert_installed_by_script(owning_packages(path),
                                                f"CMake's {entry} ({path})")


if __name__ == "__main__":
    unittest.main(argv=sys.argv[:1], verbosity=2)
