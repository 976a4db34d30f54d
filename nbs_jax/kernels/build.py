"""Builds the optional CPU attention kernel (nbs_jax/kernels/attention_cpu.cc).

    python -m nbs_jax.kernels.build             # -> nbs_jax/kernels/_lib/libnbs_attention_cpu.so
    python -m nbs_jax.kernels.build --output /path/lib.so
    python -m nbs_jax.kernels.build --generic   # no AVX-512 code, no -march=native

The library goes to `nbs_jax.kernels.library_path()`: $NBS_KERNELS_LIB if set,
else nbs_jax/kernels/_lib/ (git-ignored). It is compiled with -march=native,
so it runs on CPUs with this one's instruction sets only; `--generic` builds the
plain-loop kernels for any x86-64 (or other) CPU. Nothing builds at import
time: without a library "fused_cpu" falls back to "rows" and "auto" uses
"rows" (nbs_jax.ops.attention). The build needs a C++17 compiler ($CXX, else g++,
else c++) and jaxlib's FFI headers (`jax.ffi.include_dir()`); it embeds a hash
of the source and, for -march=native, a fingerprint of this CPU's feature
flags; the loader refuses a library built from another version of the source,
or natively for another kind of CPU.
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from nbs_jax.kernels import SOURCE, cpu_fingerprint, library_path, source_hash


class BuildError(RuntimeError):
    """The kernel could not be compiled (no compiler, or the compiler failed)."""


def compiler() -> str:
    """$CXX, else g++, else c++ from PATH; BuildError when there is none."""
    for name in (os.environ.get("CXX"), "g++", "c++"):
        if name and (found := shutil.which(name)):
            return found
    raise BuildError(
        "no C++ compiler found (set CXX, or install g++): the fused CPU attention kernel is "
        "optional; without it 'fused_cpu' and 'auto' run the pure-JAX 'rows' attention"
    )


def command(output: Path, *, generic: bool = False, cxx: str | None = None) -> list[str]:
    """The compiler command line that builds the library at `output`."""
    import jax

    flags = ["-O3", "-std=c++17", "-shared", "-fPIC", "-Wall", "-Wextra", "-Wno-unused-parameter"]
    if generic:
        flags += ["-DNBS_ATTENTION_GENERIC"]
    else:
        flags += ["-march=native", f'-DNBS_KERNEL_CPU="{cpu_fingerprint()}"']
    return [
        cxx or compiler(),
        *flags,
        "-isystem",
        jax.ffi.include_dir(),
        f'-DNBS_KERNEL_SOURCE_HASH="{source_hash()}"',
        str(SOURCE),
        "-o",
        str(output),
    ]


def build(
    output: str | Path | None = None, *, generic: bool = False, verbose: bool = False
) -> Path:
    """Compiles the kernel to `output` (default `library_path()`) and returns
    its path. Written to a temporary file and renamed, so a failed build leaves
    any previous library in place. Raises BuildError with the compiler's output."""
    output = Path(output) if output is not None else library_path()
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_name(f".{output.name}.{os.getpid()}.tmp")
    cmd = command(tmp, generic=generic)
    if verbose:
        print(shlex.join(cmd), flush=True)
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True)
    except OSError as e:
        raise BuildError(f"could not run {cmd[0]}: {e}") from e
    if proc.returncode:
        tmp.unlink(missing_ok=True)
        raise BuildError(
            f"compiling {SOURCE.name} failed ({shlex.join(cmd)}):\n"
            + "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-30:])
        )
    os.replace(tmp, output)
    return output


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m nbs_jax.kernels.build", description=__doc__)
    p.add_argument("--output", help=f"library path (default {library_path()})")
    p.add_argument("--generic", action="store_true", help="portable plain-loop kernels")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    try:
        path = build(args.output, generic=args.generic, verbose=not args.quiet)
    except BuildError as e:
        print(f"nbs_jax.kernels.build: {e}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"built {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
