"""Throughput of the nuScenes loader (`livip3d.data.nuscenes.NuScenesClips`): frames per second,
in total and per DataLoader worker, for frames of 10 LIDAR_TOP sweeps and 6 camera JPEGs of
1600 x 900 (nuScenes' size), read from a nuScenes-format fixture (`livip3d.data.nuscenes_fixture`:
the paper-scale synthetic scenes, ~250k points per 10-sweep frame, written as nuScenes files).

Usage::

    python -m benchmarks.bench_loader                          # writes a fixture into a temp folder
    python -m benchmarks.bench_loader --dataroot /tmp/fixture  # reuse (or create) a fixture there
    python -m benchmarks.bench_loader --dataroot /data/nuscenes --version v1.0-mini  # real data

Per setting (DataLoader ``num_workers`` 0, 1, 2, ...; batch of one 1-frame clip) it reads every
frame ``--epochs`` times after one warm-up frame and reports frames/s and frames/s per worker
(workers 0: the main process). With ``--image-size H W`` the images are resized (the tiny config
trains at 96 x 160). Also the time of one frame's parts in the main process: the sweeps (read +
transform), the six JPEG decodes (+ resize), the ground truth. Figures measured on a shared
machine are labelled so by the caller.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import torch


def _fixture(dataroot: str, frames: int) -> str:
    from livip3d.data import nuscenes_fixture
    from livip3d.data.scenes import paper_config

    version = "v1.0-livip3d"
    if not os.path.isfile(os.path.join(dataroot, version, "sample.json")):
        print(f"[loader] writing a paper-scale fixture ({frames} frames, 1600 x 900 JPEGs) into {dataroot} ...",
              file=sys.stderr, flush=True)
        began = time.perf_counter()
        nuscenes_fixture.write(dataroot, version=version, scenes=1, config=paper_config(num_frames=frames))
        print(f"[loader] ... {time.perf_counter() - began:.0f} s", file=sys.stderr, flush=True)
    return version


def _parts(clips) -> dict:
    """Seconds of one frame's parts, in this process (the median of every frame)."""
    import numpy as np

    points, images, truth = [], [], []
    for index in range(len(clips.items)):
        scene, start, _ = clips.items[index]
        sample = clips.scenes[scene][start]
        t0 = time.perf_counter()
        clips._points(sample)
        t1 = time.perf_counter()
        clips._cameras(sample)
        t2 = time.perf_counter()
        clips._ground_truth(scene, start)
        t3 = time.perf_counter()
        points.append(t1 - t0), images.append(t2 - t1), truth.append(t3 - t2)
    return dict(sweeps_s=float(np.median(points)), images_s=float(np.median(images)), truth_s=float(np.median(truth)))


def run(dataroot: str, version: str, workers: list[int], epochs: int, num_sweeps: int, image_size) -> dict:
    from livip3d.data.nuscenes import NuScenesClips, collate_clips

    clips = NuScenesClips(dataroot, version, clip_length=1, num_sweeps=num_sweeps, image_size=image_size)
    first = clips[0].frames[0]
    info = dict(frames=len(clips), points=int(first.points.shape[0]), image_size=list(first.images.shape[-2:]),
                sweeps=int(torch.unique(first.points[:, 4]).numel()), threads=torch.get_num_threads(),
                cpus=os.cpu_count())
    rows = []
    for count in workers:
        loader = torch.utils.data.DataLoader(clips, batch_size=1, shuffle=False, num_workers=count,
                                             collate_fn=collate_clips, persistent_workers=count > 0)
        iterator = iter(loader)
        next(iterator)  # warm-up: workers started, first files in the page cache
        for _ in iterator:
            pass
        began = time.perf_counter()
        frames = 0
        for _ in range(epochs):
            for _ in loader:
                frames += 1
        seconds = time.perf_counter() - began
        rate = frames / seconds
        rows.append(dict(workers=count, frames=frames, seconds=seconds, frames_per_s=rate,
                         frames_per_s_per_worker=rate / max(count, 1)))
        print(f"[loader] workers {count}: {rate:.2f} frames/s ({rate / max(count, 1):.2f} per worker)",
              file=sys.stderr, flush=True)
        del loader, iterator
    return dict(info=info, parts=_parts(clips), rows=rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_loader", description=__doc__.split("\n\n")[0])
    p.add_argument("--dataroot", default=None, help="a nuScenes folder, or where to write the fixture (default: a temp folder)")
    p.add_argument("--version", default=None, help="the table version (default: the fixture's v1.0-livip3d)")
    p.add_argument("--frames", type=int, default=6, help="frames of the fixture written when there is none")
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2], help="DataLoader worker counts to time")
    p.add_argument("--epochs", type=int, default=2, help="passes over the frames per setting")
    p.add_argument("--sweeps", type=int, default=10, help="LiDAR sweeps per frame")
    p.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="resize the images (default: the files' size, 900 x 1600 for nuScenes)")
    p.add_argument("--json", default=None, help="also write the figures as JSON here")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as scratch:
        dataroot = args.dataroot or scratch
        version = args.version or _fixture(dataroot, args.frames)
        result = run(dataroot, version, args.workers, args.epochs, args.sweeps, args.image_size)
    info, parts = result["info"], result["parts"]
    print(f"nuScenes loader: {info['frames']} frames of {info['sweeps']} sweeps ({info['points']} points) and 6 images "
          f"{info['image_size'][0]} x {info['image_size'][1]}; {info['cpus']} CPUs, torch threads {info['threads']}")
    print(f"one frame in the main process: sweeps {1000 * parts['sweeps_s']:.0f} ms, 6 JPEGs "
          f"{1000 * parts['images_s']:.0f} ms, ground truth {1000 * parts['truth_s']:.1f} ms")
    print(f"{'workers':>8}{'frames/s':>12}{'per worker':>12}")
    for row in result["rows"]:
        print(f"{row['workers']:>8}{row['frames_per_s']:>12.2f}{row['frames_per_s_per_worker']:>12.2f}")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(result, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
