#!/usr/bin/env python3
"""Build the vision_msgs and tf2_msgs message packages into a Python prefix (the venv) when it lacks them.

The ROS 2 Jazzy wheels that rgbd_pose installs ship rclpy, std_msgs, geometry_msgs, ... but no vision_msgs or
tf2_msgs. They do ship the message generators (rosidl, ament_cmake), so this script generates and compiles the
layouts kept in interfaces/ and installs them into the prefix, where the wheels' own message packages live.
Identical definitions give identical RIHS01 type hashes, so the result talks to a real ROS 2 Jazzy graph.

A package that the prefix's Python can already import (a sourced ROS install, say) is never built, so a real
install is never shadowed. A package built here earlier is rebuilt only when its interfaces/ files changed.

    python scripts/build_interfaces.py --prefix .venv [--build-dir build/interfaces] [--force]

Exit status: 0 built or nothing to build; 1 a build failed; 2 a build tool or the generator wheels are missing.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
INTERFACES = REPO / "interfaces"
PACKAGES = ("vision_msgs", "tf2_msgs")
# written into <prefix>/share/<pkg>/ after a build: the fingerprint of the interfaces/<pkg> files it came from
STAMP_NAME = "rgbd_pose_interfaces.sha256"
LOG_TAIL_LINES = 40


class BuildError(Exception):
    """A step of one package's build failed; the message holds the header and the tail of its output."""


def prefix_python(prefix: Path) -> Path:
    for name in ("python", "python3"):
        candidate = prefix / "bin" / name
        if candidate.exists():
            return candidate
    raise SystemExit(f"build_interfaces: no Python interpreter at {prefix / 'bin' / 'python'}")


def interpreter_env() -> dict[str, str]:
    """The environment for running the prefix's Python: this one, less the ROS wheels' bootstrap guard.

    The wheels' start-up hook (ros_wheels_bootstrapper) puts <prefix>/lib on LD_LIBRARY_PATH and re-executes the
    interpreter, once: dropping its guard lets the target interpreter add its own prefix even when this script
    runs under another one.
    """
    env = dict(os.environ)
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    return env


def import_location(python: Path, pkg: str) -> Path | None:
    """Where ``python`` imports ``<pkg>.msg`` from (checked in a child process), or None when it cannot."""
    code = f"import {pkg}.msg, {pkg}; print({pkg}.__file__)"
    result = subprocess.run([str(python), "-c", code], capture_output=True, text=True, env=interpreter_env())
    if result.returncode != 0:
        return None
    return Path(result.stdout.strip().splitlines()[-1])


def source_fingerprint(pkg: str) -> str:
    """sha256 over the relative paths and contents of interfaces/<pkg>: what a built package came from."""
    digest = hashlib.sha256()
    root = INTERFACES / pkg
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def stamp_path(prefix: Path, pkg: str) -> Path:
    return prefix / "share" / pkg / STAMP_NAME


def missing_tools() -> list[str]:
    """The build tools that are not on PATH: cmake, a C and a C++ compiler, make or ninja."""
    missing = []
    if not shutil.which("cmake"):
        missing.append("cmake")
    if not (os.environ.get("CC") and shutil.which(os.environ["CC"])) and not any(
        shutil.which(c) for c in ("cc", "gcc", "clang")
    ):
        missing.append("a C compiler (cc)")
    if not (os.environ.get("CXX") and shutil.which(os.environ["CXX"])) and not any(
        shutil.which(c) for c in ("c++", "g++", "clang++")
    ):
        missing.append("a C++ compiler (c++)")
    if not (shutil.which("ninja") or shutil.which("make")):
        missing.append("make or ninja")
    return missing


def python_include_dirs(python: Path) -> tuple[str, str]:
    """The prefix Python's C header directory and numpy's, as the generated Python bindings compile against."""
    code = "import sysconfig, numpy; print(sysconfig.get_paths()['include']); print(numpy.get_include())"
    result = subprocess.run(
        [str(python), "-c", code], capture_output=True, text=True, check=True, env=interpreter_env()
    )
    out = result.stdout.split("\n")
    return out[0].strip(), out[1].strip()


_PY_INCLUDE = re.compile(r"/include/python3\.\d+$")
_NUMPY_INCLUDE = re.compile(r"/numpy/(_core|core)/include$")


def patch_python_exports(prefix: Path, py_include: str, numpy_include: str) -> list[Path]:
    """Point the wheels' ``*__rosidl_generator_pyExport.cmake`` files at this machine's Python and numpy headers.

    The wheels were built elsewhere and these files name that builder's include directories
    (/opt/python/cp311-cp311/...); CMake refuses a target whose include directory does not exist, so configuring
    any message package that depends on them fails. Only entries that do not exist are replaced: running this
    again changes nothing. Returns the files it changed.
    """
    changed = []
    for export in sorted((prefix / "share").glob("*/cmake/*__rosidl_generator_pyExport.cmake")):
        text = export.read_text()

        def fix(match: re.Match) -> str:
            dirs = []
            for d in match.group(2).split(";"):
                if d and not os.path.isdir(d):
                    if _PY_INCLUDE.search(d):
                        d = py_include
                    elif _NUMPY_INCLUDE.search(d):
                        d = numpy_include
                dirs.append(d)
            return f'{match.group(1)}"{";".join(dirs)}"'

        new = re.sub(r'(INTERFACE_INCLUDE_DIRECTORIES\s+)"([^"]*)"', fix, text)
        if new != text:
            export.write_text(new)
            changed.append(export)
    return changed


def run_step(pkg: str, step: str, cmd: list[str], env: dict[str, str], log: Path) -> None:
    """Run one build step with its output appended to ``log``; BuildError with the output's tail when it fails."""
    with log.open("a") as f:
        f.write(f"\n$ {' '.join(cmd)}\n")
        f.flush()
        code = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT).returncode
    if code != 0:
        tail = log.read_text(errors="replace").splitlines()[-LOG_TAIL_LINES:]
        raise BuildError(
            f"==== building {pkg} failed: {step} exited with status {code} ====\n"
            + "\n".join(tail)
            + f"\n==== full log: {log} ===="
        )


def reset_stale_cache(build: Path, prefix: Path, generator: str) -> None:
    """Remove a package's build folder that was configured for another prefix or generator (CMake refuses it)."""
    cache = build / "CMakeCache.txt"
    if not cache.is_file():
        return
    text = cache.read_text(errors="replace")
    same_prefix = f"CMAKE_INSTALL_PREFIX:PATH={prefix}\n" in text
    same_generator = f"CMAKE_GENERATOR:INTERNAL={generator}\n" in text
    if not (same_prefix and same_generator):
        shutil.rmtree(build)


def build_package(pkg: str, prefix: Path, python: Path, build_root: Path, jobs: int) -> dict[str, float]:
    """Configure, build and install interfaces/<pkg> into ``prefix``; the seconds each step took."""
    generator = "Ninja" if shutil.which("ninja") else "Unix Makefiles"
    build = build_root / pkg
    reset_stale_cache(build, prefix, generator)
    build.mkdir(parents=True, exist_ok=True)
    log = build / "build.log"
    log.write_text(f"building {pkg} from {INTERFACES / pkg} into {prefix}\n")

    env = interpreter_env()
    # the prefix is the only ROS prefix of this build: its cmake configs, its ament index, its interpreter first
    env["AMENT_PREFIX_PATH"] = str(prefix)
    env["CMAKE_PREFIX_PATH"] = str(prefix)
    env["PATH"] = f"{prefix / 'bin'}{os.pathsep}{env.get('PATH', '')}"

    timings = {}
    steps = [
        (
            "configure",
            [
                "cmake",
                "-S",
                str(INTERFACES / pkg),
                "-B",
                str(build),
                "-G",
                generator,
                f"-DCMAKE_INSTALL_PREFIX={prefix}",
                f"-DCMAKE_PREFIX_PATH={prefix}",
                f"-DPython3_EXECUTABLE={prefix / 'bin' / 'python3'}",
                "-DCMAKE_BUILD_TYPE=Release",
                # tests would need ament_lint_auto and the linters, which the wheels do not all provide
                "-DBUILD_TESTING=OFF",
            ],
        ),
        ("build", ["cmake", "--build", str(build), "--parallel", str(jobs)]),
        ("install", ["cmake", "--install", str(build)]),
    ]
    for step, cmd in steps:
        start = time.monotonic()
        run_step(pkg, f"cmake {step}", cmd, env, log)
        timings[step] = time.monotonic() - start
    return timings


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--prefix", required=True, type=Path, help="the Python prefix to install into (the venv)")
    parser.add_argument(
        "--build-dir",
        type=Path,
        default=REPO / "build" / "interfaces",
        help="where CMake builds (default: build/interfaces in the repository)",
    )
    parser.add_argument(
        "--force", action="store_true", help="build even the packages the prefix's Python can already import"
    )
    parser.add_argument("--jobs", type=int, default=2, help="parallel compile jobs (default 2)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    # not resolved: a venv's bin/python is a symlink whose location, not target, makes it the venv's interpreter
    prefix = Path(os.path.abspath(args.prefix))
    python = prefix_python(prefix)

    todo = []
    for pkg in PACKAGES:
        where = import_location(python, pkg)
        ours = stamp_path(prefix, pkg)
        if where is not None and not args.force:
            if not ours.is_file():
                print(f"{pkg}: found, not building ({where})")
                continue
            if ours.read_text().strip() == source_fingerprint(pkg):
                print(f"{pkg}: found, not building (built from interfaces/{pkg}, up to date: {where})")
                continue
            print(f"{pkg}: built from an older interfaces/{pkg}, rebuilding")
        elif where is not None:
            print(f"{pkg}: found at {where}, building anyway (--force)")
        else:
            print(f"{pkg}: not importable by {python}, building it from interfaces/{pkg}")
        todo.append(pkg)
    if not todo:
        return 0

    missing = missing_tools()
    if missing:
        print(
            f"build_interfaces: cannot build {' and '.join(todo)}: missing {', '.join(missing)} on PATH.\n"
            "  Building these message packages needs cmake, a C and a C++ compiler, and make or ninja.\n"
            "  On Debian or Ubuntu: sudo apt install cmake g++ make   (ninja-build is optional and faster)\n"
            "  Otherwise install them from ROS 2 Jazzy (ros-jazzy-vision-msgs, ros-jazzy-tf2-msgs) and source\n"
            "  its setup script: packages that are importable are not built.",
            file=sys.stderr,
        )
        return 2
    if not (prefix / "share" / "rosidl_default_generators" / "cmake").is_dir():
        print(
            f"build_interfaces: the ROS message generators are not installed in {prefix}: "
            f"{python} -m pip install -r {REPO / 'requirements.txt'}",
            file=sys.stderr,
        )
        return 2

    py_include, numpy_include = python_include_dirs(python)
    patched = patch_python_exports(prefix, py_include, numpy_include)
    if patched:
        print(f"pointed {len(patched)} rosidl_generator_py export files at {py_include} and {numpy_include}")

    for pkg in todo:
        start = time.monotonic()
        try:
            timings = build_package(pkg, prefix, python, Path(os.path.abspath(args.build_dir)), args.jobs)
        except BuildError as exc:
            print(exc, file=sys.stderr)
            return 1
        if import_location(python, pkg) is None:
            check = subprocess.run(
                [str(python), "-c", f"import {pkg}.msg"], capture_output=True, text=True, env=interpreter_env()
            )
            print(f"==== building {pkg} failed: installed, but {python} cannot import it ====", file=sys.stderr)
            print(check.stderr.strip(), file=sys.stderr)
            return 1
        stamp_path(prefix, pkg).write_text(source_fingerprint(pkg) + "\n")
        steps = ", ".join(f"{step} {sec:.1f} s" for step, sec in timings.items())
        print(f"{pkg}: built and installed into {prefix} in {time.monotonic() - start:.1f} s ({steps})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
