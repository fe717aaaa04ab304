#!/usr/bin/env python3
"""Zarr shards on object storage: writing through fsspec against staging locally and uploading, and reading.

Starts moto's S3 server on 127.0.0.1 (the one the tests use) and, over interleaved repetitions of
N synthetic episodes, measures in the same run: writing a shard locally (the baseline), writing it
straight to ``s3://`` through zarr's FsspecStore, writing it locally and uploading it
(:func:`mgdata.files.remote.upload`, what ``collect --out s3://`` does), and reading every block back
from each. Medians and their ratios to the local baseline are printed; a loopback server has no
network latency, so real object stores favour staging more, not less (every block of a direct
write is a request round trip).

    python tools/bench_s3.py [--episodes 256] [--size 96] [--repeats 3]
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import socket
import statistics
import sys
import tempfile
import time

from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import ZarrShard, ZarrWriter


def _server():
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    os.environ.update(AWS_ENDPOINT_URL=f"http://127.0.0.1:{port}", AWS_ACCESS_KEY_ID="bench",
                      AWS_SECRET_ACCESS_KEY="bench", AWS_DEFAULT_REGION="us-east-1")
    return server


def _write(eps, target: str, size: int) -> None:
    with ZarrWriter(target, image_size=(size, size)) as w:
        for ep in eps:
            w.append(ep)


def _read(target: str) -> int:
    shard = ZarrShard(target)
    n = 0
    for start in range(0, len(shard), shard.block_size):
        n += len(shard.block(start, min(start + shard.block_size, len(shard)))["label"])
    return n


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--size", type=int, default=96)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    try:
        server = _server()
    except ImportError:
        print("bench_s3 needs moto's server: pip install 'moto[s3]' flask flask-cors", file=sys.stderr)
        return 2
    from mgdata.files import remote

    fs, _ = remote.filesystem("s3://bench")
    fs.mkdir("bench")
    eps = [synthetic_episode(i, seed=1, size=args.size, traj_len=2) for i in range(args.episodes)]
    times: dict[str, list[float]] = {k: [] for k in ("write local", "write s3 direct", "write local + upload",
                                                     "read local", "read s3")}
    root = tempfile.mkdtemp(prefix="bench-s3-")
    try:
        for r in range(args.repeats):
            local, direct, staged = os.path.join(root, f"l{r}.zarr"), f"s3://bench/d{r}.zarr", f"s3://bench/s{r}.zarr"
            t0 = time.perf_counter()
            _write(eps, local, args.size)
            t1 = time.perf_counter()
            _write(eps, direct, args.size)
            t2 = time.perf_counter()
            tmp = os.path.join(root, f"s{r}.zarr")
            _write(eps, tmp, args.size)
            remote.upload(tmp, staged)
            t3 = time.perf_counter()
            assert _read(local) == _read(staged) == _read(direct) == args.episodes  # warm-up and a check
            t4 = time.perf_counter()
            _read(local)
            t5 = time.perf_counter()
            _read(staged)
            t6 = time.perf_counter()
            for key, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t5 - t4, t6 - t5)):
                times[key].append(dt)
    finally:
        shutil.rmtree(root, ignore_errors=True)
        server.stop()
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{args.episodes} episodes at {args.size}², median of {args.repeats} (moto on 127.0.0.1)")
    for key, base in (("write local", "write local"), ("write s3 direct", "write local"),
                      ("write local + upload", "write local"), ("read local", "read local"),
                      ("read s3", "read local")):
        print(f"  {key:22s} {med[key]:7.2f} s  {args.episodes / med[key]:8.0f} ep/s  {med[key] / med[base]:5.2f}x "
              f"of {base}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
