#!/usr/bin/env bash
# Packs the G1 files a GPU machine needs into .g1/unitree_g1.tar.gz (git-ignored, carried with .whl/):
# the four models jaxschur.robot.g1.MODEL_FILES names and the meshes they reference, ~8.7 MB instead of
# the whole Menagerie folder's ~19 MB (the hand models and PNGs), so the tree, .whl/ (36 MB) and .g1/
# fit the device tool's 64 MiB carry limit.
#   bash experiments/gpu/pack_g1.sh
set -euo pipefail
python3 - <<'PY'
import re, tarfile
from pathlib import Path
from jaxschur.robot.g1 import MODEL_FILES, g1_dir
root = g1_dir()
names = set(MODEL_FILES.values()) | {"LICENSE", "README.md"}
for xml in MODEL_FILES.values():
    text = (root / xml).read_text()
    meshdir = (re.findall(r'meshdir="([^"]*)"', text) or [""])[0]
    for f in re.findall(r'file="([^"]*)"', text):
        names.add(f if f.endswith(".xml") else str(Path(meshdir) / f))
missing = sorted(n for n in names if not (root / n).is_file())
if missing:
    raise SystemExit(f"referenced but missing under {root}: {missing}")
Path(".g1").mkdir(exist_ok=True)
tmp = Path(".g1/unitree_g1.tar.gz.tmp")
with tarfile.open(tmp, "w:gz") as tar:
    for n in sorted(names):
        tar.add(root / n, arcname=f"unitree_g1/{n}")
tmp.replace(".g1/unitree_g1.tar.gz")
print(f".g1/unitree_g1.tar.gz: {len(names)} files, {Path('.g1/unitree_g1.tar.gz').stat().st_size / 1e6:.1f} MB")
PY
