"""Where the bilateral filter's squared AO error lies in AO-network training data (`python -m isosr_addon.training ao
dataset` shards): its RMSE over covered pixels, the share at edge pixels (fractional coverage), and how much of it
the worst 0.1 / 1 / 5% of pixels hold. A ground truth that disagrees with the render's own geometry shows as
isolated worst pixels that differ from their ground-truth neighbours far more than the filter does.

    python scripts/aonet_data_errors.py DIR [DIR ...] --out bench/aonet_data_errors.json
"""
import argparse
import glob
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon import aosr  # noqa: E402
from isosr_addon.atomic import write_json_atomic  # noqa: E402
from isosr_addon.training import aonet  # noqa: E402


def stats(data_dir: str) -> dict:
    paths = sorted(glob.glob(os.path.join(data_dir, "*.npz")))
    d = aonet.load_data(paths)
    f2 = aonet.FACTOR ** 2
    k = aosr.NET_PLANES.index("ao_bilateral")
    bil = np.stack([np.clip(aosr.depth_to_space(f[k * f2:(k + 1) * f2].astype(np.float32), aonet.FACTOR)[0], 0, 1)
                    for f in d["features"]])
    gt, cov = d["gt"].astype(np.float32), d["coverage"].astype(np.float32)
    hit = cov > 0
    edge = hit & (cov < 0.999)
    se = (bil - gt) ** 2
    worst = np.sort(se[hit])[::-1]
    share = np.cumsum(worst) / worst.sum()
    # the worst 0.1%: how far the ground truth there lies from its 8 neighbours' mean, and the filter from it
    idx = np.argsort(se, axis=None)[::-1][:max(1, hit.sum() // 1000)]
    s, y, x = np.unravel_index(idx, se.shape)
    ok = (y > 0) & (y < se.shape[1] - 1) & (x > 0) & (x < se.shape[2] - 1)
    s, y, x = s[ok], y[ok], x[ok]
    nb = np.mean([gt[s, y + dy, x + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx], axis=0)
    with np.load(paths[0]) as z:
        config = json.loads(str(z["config"]))
    return dict(data=data_dir, config=config, samples=int(len(gt)), covered_pixels=int(hit.sum()),
                edge_fraction=round(float(edge.sum() / hit.sum()), 4),
                bilateral_rmse=round(float(np.sqrt(se[hit].mean())), 5),
                bilateral_rmse_interior=round(float(np.sqrt(se[hit & ~edge].mean())), 5),
                edge_share=round(float(se[edge].sum() / se[hit].sum()), 4),
                worst_share={str(q): round(float(share[int(q / 100 * len(worst))]), 4) for q in (0.1, 1, 5)},
                worst_gt_to_neighbours=round(float(np.median(np.abs(gt[s, y, x] - nb))), 4),
                worst_filter_to_gt_neighbours=round(float(np.median(np.abs(bil[s, y, x] - nb))), 4))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--out")
    args = ap.parse_args()
    doc = dict(command="python scripts/aonet_data_errors.py " + " ".join(sys.argv[1:]),
               runs=[stats(d) for d in args.dirs])
    print(json.dumps(doc, indent=1))
    if args.out:
        write_json_atomic(args.out, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
