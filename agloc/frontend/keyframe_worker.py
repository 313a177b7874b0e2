"""Worker process of the odometry's keyframe clouds: ``python -m agloc.frontend.keyframe_worker``.

Voxelizing, ground-segmenting and writing a keyframe cloud (``agloc.frontend.odometry.write_keyframe_cloud``)
costs about as much CPU as registering the sweeps between two keyframes, and small_gicp and Open3D
hold the GIL for their whole calls, so a thread cannot overlap the two: a second process can. The
odometry (``agloc.frontend.odometry._KeyframeWorker``) sends one JSON line per keyframe on stdin, naming an
``.npy`` file with the deskewed sweep that it wrote beside the keyframe; this process writes the
keyframe npz, deletes the ``.npy`` and answers ``ok <index>`` on stdout, or ``error <index> <message>``
and exits non-zero. It exits 0 at the end of its input.
"""

from __future__ import annotations

import json
import os
import sys
import traceback
from pathlib import Path

import numpy as np


def main() -> int:
    # answers go on a private copy of stdout; anything a library prints (Open3D writes its warnings
    # to stdout, also from C++) goes to stderr and cannot corrupt them
    reply = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    sys.stdout = sys.stderr

    from agloc.frontend.odometry import write_keyframe_cloud

    for line in sys.stdin:
        if not line.strip():
            continue
        job = json.loads(line)
        k = int(job["index"])
        try:
            src = Path(job["points"])
            pts = np.load(src)
            write_keyframe_cloud(Path(job["path"]), pts, index=k, stamp=float(job["stamp"]),
                                 T_map_lidar=np.asarray(job["T_map_lidar"], dtype=np.float64),
                                 voxel_m=float(job["voxel_m"]),
                                 sensor_height_m=None if job["sensor_height_m"] is None
                                 else float(job["sensor_height_m"]))
            src.unlink(missing_ok=True)
        except Exception as exc:  # reported to the odometry, which raises it
            msg = f"{type(exc).__name__}: {exc}".replace("\n", " ")
            traceback.print_exc(file=sys.stderr)
            reply.write(f"error {k} {msg}\n")
            reply.flush()
            return 1
        reply.write(f"ok {k}\n")
        reply.flush()
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (BrokenPipeError, KeyboardInterrupt):  # the odometry is gone: nobody to answer
        sys.exit(1)
