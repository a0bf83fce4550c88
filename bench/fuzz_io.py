"""Seeded mutation fuzzer over every `sne.io` point cloud reader.

    python bench/fuzz_io.py --inputs 100000 --seed 0        # long run (bench/RESULTS.md)
    python bench/fuzz_io.py --inputs 300 --seed 1           # what tests/test_fuzz_io.py runs

Seeds: small valid files of every reader's format (.xyz, ASCII/binary-LE/binary-BE
PLY with faces and a vertex list property, ASCII/binary PCD, plain and
structured .npy, LAS 1.2 and 1.4, LAZ), each with a known point count. Each
input is one seed with one to three mutations: bytes flipped, bytes inserted or
deleted, truncation, junk appended, a header line duplicated or dropped, a
header number rewritten (0, -1, huge, the count +-1, a random value), or the
point count itself changed where the format stores it.

Every input runs in a persistent worker subprocess (restarted after a crash or a
hang), so a segfault or abort is caught and counted. Per input the worker
reports the outcome and the tracemalloc peak of the read. Counted:

* crash: the worker died while reading;
* hang: no answer within 2 s;
* over-allocation: tracemalloc peak > 4 x file size + 1 MiB (numpy's buffers are
  traced, so a header count that drives an allocation shows up here);
* leak: an exception other than CloudFileError / FileNotFoundError / PermissionError /
  IsADirectoryError, or a CloudFileError whose message does not name the file or
  spans several lines;
* silent misread: the read succeeded but the point count differs from the count
  the mutated file's own structure declares: the PLY `element vertex` count, the
  PCD POINTS (or WIDTH x HEIGHT), the .npy header's shape[0], the LAS header's
  point count, or for .xyz the number of lines (split at b"\\n") holding a token
  outside a `#` comment. A file that reads with the seed's count while declaring
  another also counts. A mutation that changes both the declaration and the data
  consistently (e.g. truncating an .xyz at a line break) is not a misread.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import re
import select
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HANG_S = 2.0
ALLOC_FACTOR, ALLOC_CONST = 4, 1 << 20
N_SEED = 300


# --------------------------------------------------------------------------- #
# Seeds


def make_seeds(folder: Path) -> dict:
    """Write the seed files into `folder`; returns {name: (path, n_points)}."""
    sys.path.insert(0, str(ROOT))
    from sne import io as sio

    rng = np.random.default_rng(12345)
    n = N_SEED
    pts = rng.normal(size=(n, 3)) * 5 + [10.0, -3.0, 2.0]
    nrm = rng.normal(size=(n, 3)).astype(np.float32)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    props = {"intensity": rng.integers(0, 60000, n).astype(np.uint16), "quality": rng.random(n).astype(np.float32)}
    seeds = {}

    def put(name, writer):
        path = folder / name
        writer(path)
        seeds[name] = (str(path), n)

    put("six.xyz", lambda p: p.write_text("".join(f"{a:.6f} {b:.6f} {c:.6f} {r} {g} {bl}\n" for (a, b, c), r, g, bl
                                                  in zip(pts, *rng.integers(0, 256, (3, n))))))
    faces = np.stack([np.arange(n - 2), np.arange(1, n - 1), np.arange(2, n)], axis=1).astype(np.int32)
    for name, text, bo in (("a.ply", True, "<"), ("le.ply", False, "<"), ("be.ply", False, ">")):
        def w(p, text=text, bo=bo):
            from sne.io.ply import PlyElement, PlyProperty

            face = PlyElement("face", len(faces), [PlyProperty("vertex_indices", "i4", "u1")], {"vertex_indices": faces})
            meta = {"text": text, "byte_order": bo, "n_input": n, "other_elements": [face]}
            uv = {"texcoord": rng.random((n, 2)).astype(np.float32), **props}
            sio.write_cloud(p, pts, nrm, uv, like=sio.Cloud(pts, nrm, uv, meta))
        put(name, w)
    put("a.pcd", lambda p: sio.write_cloud(p, pts, nrm, props, like=sio.Cloud(pts, nrm, props, {"data": "ascii"})))
    put("b.pcd", lambda p: sio.write_cloud(p, pts, nrm, props))
    put("plain.npy", lambda p: sio.write_cloud(p, pts, nrm))
    put("struct.npy", lambda p: sio.write_cloud(p, pts, nrm, props))
    try:
        import laspy  # noqa: F401
    except ImportError:
        return seeds
    utm = pts + [500000.0, 4500000.0, 100.0]
    put("a.las", lambda p: sio.write_cloud(p, utm, nrm, props))
    put("b.laz", lambda p: sio.write_cloud(p, utm, nrm, props))
    return seeds


# --------------------------------------------------------------------------- #
# The structure's own count (the misread oracle)


def declared_count(name: str, data: bytes):
    """The point count the file's structure declares, or None when it declares none readable."""
    ext = Path(name).suffix
    try:
        if ext == ".xyz":
            rows = 0
            for line in data.split(b"\n"):
                if line.split(b"#", 1)[0].decode("utf-8", errors="replace").split():
                    rows += 1
            return rows
        if ext == ".ply":
            head = data[: data.find(b"end_header")].decode("ascii", errors="replace")
            m = [t[2] for t in (ln.split() for ln in head.split("\n")) if t[:2] == ["element", "vertex"] and len(t) == 3]
            return int(m[0]) if len(m) == 1 else None
        if ext == ".pcd":
            head = data.split(b"\nDATA", 1)[0].decode("ascii", errors="replace")
            keys = {t[0].upper(): t[1:] for t in (ln.split() for ln in head.split("\n")) if t}
            if keys.get("POINTS"):
                return int(keys["POINTS"][0])
            w, h = keys.get("WIDTH"), keys.get("HEIGHT")
            return int(w[0]) * (int(h[0]) if h else 1) if w else None
        if ext == ".npy":
            m = re.search(rb"'shape': \((\d+)", data[:4096])
            return int(m.group(1)) if m else None
        if ext in (".las", ".laz"):
            legacy = struct.unpack_from("<I", data, 107)[0]
            if data[25] >= 4 and len(data) >= 255:
                big = struct.unpack_from("<Q", data, 247)[0]
                return big if big else legacy
            return legacy
    except (ValueError, IndexError, struct.error):
        return None
    return None


# --------------------------------------------------------------------------- #
# Mutations


_NUM = re.compile(rb"-?\d+")


def _header_span(name: str, data: bytes) -> int:
    ext = Path(name).suffix
    if ext == ".ply":
        i = data.find(b"end_header")
        return i + 11 if i >= 0 else min(len(data), 400)
    if ext == ".pcd":
        i = data.find(b"\nDATA")
        j = data.find(b"\n", i + 1) if i >= 0 else -1
        return j + 1 if j >= 0 else min(len(data), 400)
    if ext == ".npy":
        return min(len(data), 128)
    if ext in (".las", ".laz"):
        return min(len(data), 375)
    return min(len(data), 200)


def mutate(name: str, data: bytes, rnd: random.Random, n_seed: int) -> bytes:
    b = bytearray(data)
    for _ in range(rnd.choice((1, 1, 1, 2, 3))):
        kind = rnd.randrange(10)
        hs = _header_span(name, bytes(b))
        if not b:
            b = bytearray(rnd.randbytes(rnd.randrange(1, 64)))
            continue
        if kind == 0:  # flip bytes anywhere
            for _ in range(rnd.randrange(1, 9)):
                b[rnd.randrange(len(b))] = rnd.randrange(256)
        elif kind == 1:  # flip bytes in the header
            for _ in range(rnd.randrange(1, 4)):
                b[rnd.randrange(max(hs, 1))] = rnd.choice((0, 9, 10, 11, 12, 13, 32, 45, 48, 57, 255, rnd.randrange(256)))
        elif kind == 2:  # truncate
            del b[rnd.randrange(len(b)) :]
        elif kind == 3:  # insert or delete a run
            i = rnd.randrange(len(b))
            if rnd.random() < 0.5:
                b[i:i] = rnd.randbytes(rnd.randrange(1, 16))
            else:
                del b[i : i + rnd.randrange(1, 16)]
        elif kind == 4:  # append junk (or a copy of the tail: more rows than declared)
            b += rnd.randbytes(rnd.randrange(1, 64)) if rnd.random() < 0.5 else b[-rnd.randrange(1, 200) :]
        elif kind in (5, 6):  # duplicate or drop a header line
            head = bytes(b[:hs])
            lines = head.split(b"\n")
            if len(lines) > 2:
                i = rnd.randrange(len(lines) - 1)
                if kind == 5:
                    lines.insert(i, lines[i])
                else:
                    del lines[i]
                b[:hs] = b"\n".join(lines)
        else:  # rewrite a number in the header (or the LAS/npy count fields)
            ext = Path(name).suffix
            if ext in (".las", ".laz") and len(b) >= 111:
                off = rnd.choice((107, 107, 96, 94, 105, 247))
                if off + 4 <= len(b):
                    struct.pack_into("<I", b, off, _new_count(rnd, n_seed) & 0xFFFFFFFF)
                continue
            nums = list(_NUM.finditer(bytes(b[:hs])))
            if nums:
                m = rnd.choice(nums)
                b[m.start() : m.end()] = str(_new_count(rnd, int(m.group()) if len(m.group()) < 12 else n_seed)).encode()
    return bytes(b)


def _new_count(rnd: random.Random, old: int) -> int:
    return rnd.choice((0, -1, old + 1, old - 1, old * 2, 2**31 - 1, 2**32 + 3, 10**12, rnd.randrange(-5, 10**6)))


# --------------------------------------------------------------------------- #
# Worker


WORKER = r"""
import json, sys, time, tracemalloc, warnings
sys.path.insert(0, sys.argv[1])
warnings.simplefilter("ignore")
from sne import io as sio
import laspy  # noqa: F401 (imported up front so its import is not counted as an allocation)
OK = (sio.CloudFileError, FileNotFoundError, PermissionError, IsADirectoryError)
out = sys.stdout
sys.stdout = sys.stderr
out.write("ready\n")
out.flush()
for line in sys.stdin:
    path = line.rstrip("\n")
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        n = len(sio.read_cloud(path))
        res = {"status": "ok", "n": n}
    except OK as exc:
        msg = str(exc)
        res = {"status": "error", "clean": (path in msg) and ("\n" not in msg), "msg": msg[:300]}
    except BaseException as exc:
        res = {"status": "leak", "type": type(exc).__name__, "msg": str(exc)[:300]}
    res["peak"] = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    res["s"] = time.perf_counter() - t0
    out.write(json.dumps(res) + "\n")
    out.flush()
"""


class Worker:
    def __init__(self):
        self.proc = None

    def start(self):
        self.proc = subprocess.Popen([sys.executable, "-c", WORKER, str(ROOT)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, bufsize=0)
        # Wait for the imports (torch comes with sne) so that start-up never counts as a hang.
        if self.proc.stdout.readline() != b"ready\n":
            raise RuntimeError("fuzz worker failed to start")

    def run(self, path: str) -> dict:
        if self.proc is not None and self.proc.poll() is not None:
            rc = self.proc.returncode
            self._close()
            return {"status": "crash", "rc": rc}
        if self.proc is None:
            self.start()
        self.proc.stdin.write((path + "\n").encode())
        buf = b""
        deadline = time.monotonic() + HANG_S + 1.0  # + pipe and start-up slack; the worker's own time decides
        while not buf.endswith(b"\n"):
            left = deadline - time.monotonic()
            ready, _, _ = select.select([self.proc.stdout], [], [], max(left, 0))
            if not ready:
                self.kill()
                return {"status": "hang"}
            chunk = os.read(self.proc.stdout.fileno(), 65536)
            if not chunk:
                rc = self.proc.wait()
                self._close()
                return {"status": "crash", "rc": rc}
            buf += chunk
        return json.loads(buf)

    def kill(self):
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            self._close()

    def _close(self):
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                f.close()
            except OSError:  # a broken pipe to a dead worker
                pass
        self.proc = None


def fuzz(inputs: int, seed: int, workdir: Path, log=None) -> dict:
    seeds = make_seeds(workdir)
    names = sorted(seeds)
    blobs = {k: Path(seeds[k][0]).read_bytes() for k in names}
    rnd = random.Random(seed)
    counts = {"inputs": 0, "crashes": 0, "hangs": 0, "over_allocations": 0, "leaks": 0, "misreads": 0,
              "read_ok": 0, "errors": 0}
    examples: dict[str, list] = {}
    worker = Worker()
    t0 = time.perf_counter()
    try:
        # The unmutated seeds must read with their known counts (else the oracle is wrong).
        for k in names:
            r = worker.run(seeds[k][0])
            if r.get("status") != "ok" or r["n"] != seeds[k][1]:
                raise RuntimeError(f"seed {k} does not read back: {r}")
        for i in range(inputs):
            k = names[i % len(names)]
            data = mutate(k, blobs[k], rnd, seeds[k][1])
            path = workdir / f"m{Path(k).stem}{Path(k).suffix}"
            path.write_bytes(data)
            r = worker.run(str(path))
            counts["inputs"] += 1
            bad = None
            st = r["status"]
            if st == "crash":
                bad = "crashes"
            elif st == "hang" or r.get("s", 0) > HANG_S:
                bad = "hangs"
            elif st == "leak" or (st == "error" and not r["clean"]):
                bad = "leaks"
            elif st == "ok":
                counts["read_ok"] += 1
                declared = declared_count(k, data)
                if declared is None or r["n"] != declared:
                    bad = "misreads"
            else:
                counts["errors"] += 1
            if st in ("ok", "error", "leak") and r["peak"] > ALLOC_FACTOR * len(data) + ALLOC_CONST:
                counts["over_allocations"] += 1
                examples.setdefault("over_allocations", []).append((k, i, r["peak"], len(data)))
            if bad:
                counts[bad] += 1
                ex = examples.setdefault(bad, [])
                if len(ex) < 5:
                    keep = workdir / f"{bad}_{i}{Path(k).suffix}"
                    keep.write_bytes(data)
                    ex.append((k, i, str(keep), {kk: v for kk, v in r.items() if kk != "peak"}))
            if log and (i + 1) % 5000 == 0:
                log(f"{i + 1} inputs, {time.perf_counter() - t0:.0f} s: {counts}")
    finally:
        worker.kill()
    counts["wall_s"] = round(time.perf_counter() - t0, 1)
    counts["examples"] = examples
    return counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--inputs", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, help="folder for seeds and failing inputs (default: a temp folder)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        res = fuzz(args.inputs, args.seed, work, log=lambda s: print(s, file=sys.stderr, flush=True))
    print(json.dumps(res, indent=1, default=str))
    bad = sum(res[k] for k in ("crashes", "hangs", "over_allocations", "leaks", "misreads"))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
