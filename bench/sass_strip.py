"""Count the SASS instructions of the uint8 strip kernel, block by block, without a GPU.

Warp's NVRTC compiles the kernel to PTX for sm_90 (``wp.compile_aot_module``); ptxas (a CUDA
toolkit's, on PATH) assembles it and nvdisasm (``pip install nvidia-cuda-nvdisasm``, or a
toolkit's) lists it. Each straight-line block is printed with its size and its global and constant
loads, so the per-thread and per-pixel paths can be added up (bench/RESULTS.md, session 15).

    python bench/sass_strip.py [--channels 3] [--alpha] [--no-radial] [--extended] [--guard] [--hoist] [--tangential]
                               [--strip 4] [--frames 1 [--whole]] [--words [--pairs [--row-bytes N]]] [--stage] [--wstore] [--band 1] [--quad] [--border constant]
                               [--arch 90] [--dump FILE]
"""
import argparse
import glob
import os
import re
import shutil
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def _nvdisasm():
    exe = shutil.which("nvdisasm")
    if exe:
        return exe
    try:
        import nvidia

        for root in nvidia.__path__:
            hits = glob.glob(os.path.join(root, "**", "bin", "nvdisasm"), recursive=True)
            if hits:
                return hits[0]
    except ImportError:
        pass
    sys.exit("no nvdisasm: pip install nvidia-cuda-nvdisasm, or put a CUDA toolkit's bin on PATH")


def blocks(sass: str):
    """[(label, [instruction, ...]), ...]: straight-line blocks, split at labels and after branches."""
    out, cur = [], ["entry", []]
    for line in sass.splitlines():
        m = re.match(r"^(\.L_x_\d+):", line)
        if m:
            out.append(cur)
            cur = [m.group(1), []]
            continue
        m = re.match(r"^\s+/\*[0-9a-f]{4,}\*/\s+(.*?)\s*;", line)
        if m:
            cur[1].append(m.group(1))
            if re.search(r"\b(BRA|EXIT|RET)\b", m.group(1)):
                out.append(cur)
                cur = [cur[0] + "+", []]
    out.append(cur)
    return [(name, ins) for name, ins in out if ins]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--channels", type=int, default=3)
    ap.add_argument("--alpha", action="store_true", help="rows with alpha terms (the paper model)")
    ap.add_argument("--no-radial", action="store_true", help="rows whose k is 0")
    ap.add_argument("--extended", action="store_true", help="rows with a k2 or k3 term")
    ap.add_argument("--guard", action="store_true", help="the fold / horizon test")
    ap.add_argument("--hoist", action="store_true", help="q k formed once a thread (A/B candidate)")
    ap.add_argument("--tangential", action="store_true", help="rows with p1, p2 terms")
    ap.add_argument("--strip", type=int, default=None, help="pixels a thread (default strip_u8.STRIP)")
    ap.add_argument("--frames", type=int, default=1, help="frames a thread (session 18's A/B candidate)")
    ap.add_argument("--whole", action="store_true", help="with --frames: batches of whole frame groups")
    ap.add_argument("--words", action="store_true", help="RGB taps by aligned word loads")
    ap.add_argument("--pairs", action="store_true", help="with --words: row pairs by address, dp2a (session 23)")
    ap.add_argument("--row-bytes", type=int, default=0, help="with --pairs: the input row stride built in")
    ap.add_argument("--stage", action="store_true", help="RGB, frames > 1: a warp's runs stored through shared memory")
    ap.add_argument("--wstore", action="store_true", help="a warp's RGB pixels stored as aligned words (shuffles)")
    ap.add_argument("--band", type=int, default=1, help="rows a band (session 20)")
    ap.add_argument("--quad", action="store_true", help="1 channel: 4 consecutive pixels a thread (session 21)")
    ap.add_argument("--dump", default=None, help="write the whole SASS listing to this file")
    ap.add_argument("--border", default="constant")
    ap.add_argument("--arch", type=int, default=90)
    a = ap.parse_args()
    ptxas = shutil.which("ptxas") or sys.exit("no ptxas on PATH (a CUDA toolkit's)")
    import warp as wp

    wp.config.quiet = True
    wp.init()
    from kernels import strip_u8

    k = strip_u8.get_kernel_strip(a.channels, a.border, 11, a.alpha, a.strip or strip_u8.STRIP, False,
                                  not a.no_radial, a.extended, a.guard, a.hoist, a.tangential, a.frames, a.whole,
                                  words=a.words, wstore=a.wstore, band=a.band, quad=a.quad,
                                  pairs=a.pairs, stage=a.stage, row_bytes=a.row_bytes)
    with tempfile.TemporaryDirectory() as tmp:
        (ptx,) = wp.compile_aot_module(k.module, arch=a.arch, module_dir=tmp, use_ptx=True)
        text = open(ptx).read()
        # NVRTC may write a newer PTX ISA version than an older ptxas reads; this kernel uses nothing new
        ver = subprocess.run([ptxas, "--version"], capture_output=True, text=True).stdout
        m = re.search(r"release (\d+)\.(\d+)", ver)
        if m and int(m.group(1)) >= 13:
            text = re.sub(r"^\.version \d+\.\d+", f".version 9.{min(int(m.group(2)), 9)}", text, flags=re.M)
        src = os.path.join(tmp, "k.ptx")
        open(src, "w").write(text)
        cubin = os.path.join(tmp, "k.cubin")
        r = subprocess.run([ptxas, f"-arch=sm_{a.arch}", "-O3", "-v", src, "-o", cubin], capture_output=True, text=True)
        if r.returncode:
            sys.exit(r.stderr)
        print(" ".join(re.findall(r"Used \d+ registers", r.stderr)))
        sass = subprocess.run([_nvdisasm(), "-c", cubin], capture_output=True, text=True, check=True).stdout
        if a.dump:  # the SASS, and the PTX beside it
            open(a.dump, "w").write(sass)
            open(a.dump + ".ptx", "w").write(text)
    total = 0
    for name, ins in blocks(sass):
        total += len(ins)
        ldg = sum("LDG" in i for i in ins)
        ldc = sum("LDC" in i for i in ins)
        print(f"{name:<12} {len(ins):4d}  ldg {ldg:2d}  ldc {ldc:2d}   {ins[0][:44]:<44} ... {ins[-1][:44]}")
    print(f"{total} instructions in all")


if __name__ == "__main__":
    main()
