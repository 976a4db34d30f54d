"""Builds the fused CPU attention kernel into the per-user cache.

Nothing has to run this: the first process that wants the kernel compiles it
(`ensure()`, from `nbs_jax.kernels.load`). By hand, to build ahead of time
(e.g. into an image) or to retry after a failed build:

    python -m nbs_jax.kernels.build                 # into the cache, unless it is there
    python -m nbs_jax.kernels.build --force         # again
    python -m nbs_jax.kernels.build --output lib.so # elsewhere (load it with $NBS_KERNELS_LIB)

The build needs a C++17 compiler ($CXX, else g++, else c++) and jaxlib's FFI
headers (`jax.ffi.include_dir()`), and no -march: the per-instruction-set
kernels carry their own target attributes and the library picks among them
at run time, so it runs on any CPU of its architecture. The library's name
in `nbs_jax.kernels.cache_dir()` carries the sources' hash and a hash of the
compiler (its resolved path and `--version`), of jaxlib's version and of the
flags; it embeds the sources' hash, which the loader checks.

Concurrent builders (two processes starting at once) are serialised by an
exclusive lock (fcntl.flock) on a file beside the library, and the library
appears by an atomic rename of a finished temporary file, so a reader that
finds it finds it whole. A failed build leaves a .failed note beside where
the library would be, so later processes do not try again each time they
start; this command retries regardless.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import logging
import os
import shlex
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

from nbs_jax.kernels import CACHE_ENV, SOURCES, cache_dir, source_hash

log = logging.getLogger("nbs_jax.kernels")

LIBRARY_STEM = "libnbs_attention_cpu"
FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-pthread", "-Wall", "-Wextra")
COMPILED = [p for p in SOURCES if p.suffix == ".cc"]


class BuildError(RuntimeError):
    """The kernel could not be compiled (no compiler, or the compiler failed)."""


def compiler() -> str:
    """$CXX, else g++, else c++ from PATH; BuildError when there is none."""
    for name in (os.environ.get("CXX"), "g++", "c++"):
        if name and (found := shutil.which(name)):
            return found
    raise BuildError(
        "no C++ compiler found, so CPU attention runs in pure JAX ('rows' or 'xla'); for the "
        "fused kernel install one (Debian/Ubuntu: apt-get install g++) or set CXX; "
        "NBS_KERNELS=off turns the kernel off"
    )


@functools.cache
def _identity(cxx: str) -> str:
    """The compiler, as its resolved path and `--version` output."""
    try:
        proc = subprocess.run([cxx, "--version"], capture_output=True, text=True, timeout=60)
        version = proc.stdout.strip()
    except (OSError, subprocess.SubprocessError) as e:
        raise BuildError(f"could not run {cxx} --version: {e}") from e
    return f"{os.path.realpath(cxx)}\n{version}"


def library_key(cxx: str | None = None) -> str:
    """The sources' hash, then a hash of the compiler, jaxlib and the flags."""
    import jaxlib

    cxx = cxx or compiler()
    toolchain = "\n".join((_identity(cxx), f"jaxlib {jaxlib.__version__}", *FLAGS))
    return f"{source_hash()}-{hashlib.sha256(toolchain.encode()).hexdigest()[:12]}"


def cached_library(cxx: str | None = None) -> Path:
    """Where the build for these sources and this compiler lives in the cache."""
    return cache_dir() / f"{LIBRARY_STEM}-{library_key(cxx)}.so"


def command(output: Path, *, cxx: str | None = None) -> list[str]:
    """The compiler command line that builds the library at `output`."""
    import jax

    return [
        cxx or compiler(),
        *FLAGS,
        "-isystem",
        jax.ffi.include_dir(),
        f'-DNBS_KERNEL_SOURCE_HASH="{source_hash()}"',
        *map(str, COMPILED),
        "-o",
        str(output),
    ]


@contextlib.contextmanager
def _exclusive(path: Path) -> Iterator[None]:
    """Holds an exclusive lock on `path` (created if need be), across processes."""
    try:
        import fcntl
    except ImportError:  # not POSIX: the atomic rename alone keeps readers safe
        yield
        return
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _failure_note(output: Path) -> Path:
    return output.with_name(output.name + ".failed")


def build(output: str | Path | None = None, *, force: bool = False, verbose: bool = False) -> Path:
    """Compiles the kernel to `output` (default `cached_library()`), unless a
    library is there already (`force`: regardless), and returns its path.
    Raises BuildError with the compiler's output, or with why the folder
    cannot be written."""
    cxx = compiler()
    output = Path(output) if output is not None else cached_library(cxx)
    try:
        output.parent.mkdir(parents=True, exist_ok=True)
        with _exclusive(output.with_name(output.name + ".lock")):
            if output.is_file() and not force:
                return output
            _compile(output, cxx, verbose)
            _failure_note(output).unlink(missing_ok=True)
    except OSError as e:
        raise BuildError(
            f"cannot write the kernel library to {output.parent} ({e}); set "
            f"{CACHE_ENV} to a writable folder"
        ) from e
    return output


def _compile(output: Path, cxx: str, verbose: bool) -> None:
    """Compiles into a temporary file beside `output`, then renames it there."""
    tmp = output.with_name(f".{output.name}.{os.getpid()}.tmp")
    cmd = command(tmp, cxx=cxx)
    if verbose:
        print(shlex.join(cmd), flush=True)
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True)
    except OSError as e:
        raise BuildError(f"could not run {cmd[0]}: {e}") from e
    if proc.returncode:
        tmp.unlink(missing_ok=True)
        raise BuildError(
            f"compiling the fused CPU attention kernel failed ({shlex.join(cmd)}):\n"
            + "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-30:])
        )
    os.replace(tmp, output)


def ensure() -> Path:
    """The cached library, compiled first (logged) if it is not there yet.
    Raises BuildError when there is no compiler, when compiling fails (noted
    in the cache), or when an earlier build here failed (its note)."""
    output = cached_library()
    if output.is_file():
        return output
    note = _failure_note(output)
    if note.is_file():
        raise BuildError(
            f"an earlier build of the fused CPU attention kernel failed ({note}), so CPU "
            "attention runs in pure JAX; retry with: python -m nbs_jax.kernels.build"
        )
    # The process pauses for the compiler, once per machine and version: a
    # warning, so that the pause is explained where nothing shows INFO.
    log.warning(
        "nbs_jax.kernels: compiling the fused CPU attention kernel into %s (once; a few seconds)",
        output.parent,
    )
    try:
        return build(output)
    except BuildError as e:
        with contextlib.suppress(OSError):
            note.write_text(f"{e}\n")
        raise


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m nbs_jax.kernels.build",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--output", help="library path (default: the per-user cache)")
    p.add_argument("--force", action="store_true", help="rebuild even if the library exists")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    try:
        path = build(args.output, force=args.force, verbose=not args.quiet)
    except BuildError as e:
        print(f"nbs_jax.kernels.build: {e}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"built {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
