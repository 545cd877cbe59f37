"""PROBE (not in main): the drivable mask (map.json's semantic_prior PNG, 0.1 m/px, the devkit's
MapMask placement) sampled at full resolution in each key frame's ego frame on a strip ahead:
x = 2..48 m (2 m), y = -12..12 m (2 m). Writes OUT (F, 312) uint8, the raw strip, and
OUT minus .npy + -bands.npy (F, 72) float32: per distance the drivable share of y <= -6, |y| <= 4,
y >= 6 m (what curation.pool.maps.road_strip computes in main, there on 0.5 m cells).

    python probe_road.py DATAROOT VERSION /tmp/s35/mapstrip.npy"""
import json
import os
import sys

import numpy as np
from PIL import Image

from curation.pool.nuscenes import load_nuscenes

root, version, out = sys.argv[1], sys.argv[2], sys.argv[3]
pool = load_nuscenes(root, version)
with open(os.path.join(root, version, "log.json")) as f:
    logs = json.load(f)
with open(os.path.join(root, version, "map.json")) as f:
    maps = json.load(f)
loc_of_log = {r["token"]: r["location"] for r in logs}
mask_of_loc = {}
for m in maps:
    locs = {loc_of_log[t] for t in m["log_tokens"] if t in loc_of_log}
    img = np.array(Image.open(os.path.join(root, m["filename"]))) > 127
    for loc in locs:
        mask_of_loc[loc] = img
X, Y = np.meshgrid(np.arange(2, 49, 2.0), np.arange(-12, 13, 2.0), indexing="ij")
fr = pool.frames
loc = pool.clips.loc[fr["clip_id"].to_numpy(), "location"].to_numpy()
F = np.zeros((len(fr), X.size), np.uint8)
x, y, yaw = fr["x"].to_numpy(), fr["y"].to_numpy(), fr["yaw"].to_numpy()
for L, mask in mask_of_loc.items():
    r = np.flatnonzero(loc == L)
    c, s = np.cos(yaw[r])[:, None], np.sin(yaw[r])[:, None]
    gx = x[r, None] + c * X.ravel() - s * Y.ravel()
    gy = y[r, None] + s * X.ravel() + c * Y.ravel()
    H, W = mask.shape
    px = np.floor(gx / 0.1).astype(np.int64)
    py = np.floor(H - gy / 0.1).astype(np.int64)
    ok = (px >= 0) & (px < W) & (py >= 0) & (py < H)
    v = np.zeros(px.shape, np.uint8)
    v[ok] = mask[py[ok], px[ok]]
    F[r] = v
print(F.shape, F.mean(), {k: v.shape for k, v in mask_of_loc.items()})
np.save(out, F)
G = F.reshape(-1, 24, 13).astype(np.float32)
np.save(out[:-4] + "-bands.npy", np.stack([G[:, :, 0:4].mean(2), G[:, :, 4:9].mean(2), G[:, :, 9:13].mean(2)], 2).reshape(len(G), -1))
