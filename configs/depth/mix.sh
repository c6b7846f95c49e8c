#!/usr/bin/env bash
# bash configs/depth/mix.sh [LAYERS [SLANTED]]: data/synth_mix (data/synth_mix_LAYERS for another LAYERS
# than 960), the street training scenes 0-1459 of data/synth_train and the layered training
# scenes 0 to LAYERS-1 (at most 960) of data/synth_layers_train, as symbolic links in one KITTI
# layout (names s001234 and l000123), for configs/depth/stage1_mix*.toml. With SLANTED, the
# folder is data/synth_mix_LAYERS_pSLANTED and also holds the photograph stereo scenes 0 to
# SLANTED-1 of data/slanted_train (`effiscene synth --family slanted`; names p000123). The last 40 scenes of each set are their
# tuning splits and stay out; they are linked into data/tune_streets and data/tune_layers (names
# kept), for `effiscene eval kitti2015` to pick on. Idempotent: an existing link is left as it is.
set -euo pipefail
cd "$(dirname "$0")/../.."
for d in data/synth_train data/synth_layers_train; do
  [ -d "$d/training/image_2" ] || { echo "error: $d: no such scene folder (see configs/depth/train.sh)" >&2; exit 2; }
done
LAYERS=${1:-960}; SLANTED=${2:-0}
[[ $LAYERS =~ ^[0-9]+$ ]] && [ "$LAYERS" -le 960 ] || { echo "error: LAYERS must be 0..960, got $LAYERS" >&2; exit 2; }
[[ $SLANTED =~ ^[0-9]+$ ]] || { echo "error: SLANTED must be a count, got $SLANTED" >&2; exit 2; }
MIX=data/synth_mix; [ "$LAYERS" -eq 960 ] || MIX=data/synth_mix_$LAYERS
if [ "$SLANTED" -gt 0 ]; then
  MIX=data/synth_mix_${LAYERS}_p$SLANTED
  [ -d data/slanted_train/training/image_2 ] || { echo "error: data/slanted_train: no such scene folder (see configs/depth/train.sh)" >&2; exit 2; }
fi
python - "$MIX" "$LAYERS" "$SLANTED" <<'PY'
import os
import sys
from pathlib import Path


def link(src: Path, out: Path, prefix: str, lo: int, hi: int) -> None:
    for sub in sorted(p for p in src.iterdir() if p.is_dir()):
        (out / sub.name).mkdir(parents=True, exist_ok=True)
        for f in sub.iterdir():
            stem = f.name[:6]
            if stem.isdigit() and lo <= int(stem) < hi:
                dst = out / sub.name / (prefix + f.name)
                if not dst.is_symlink():
                    os.symlink(os.path.relpath(f, dst.parent), dst)


streets, layers = Path("data/synth_train/training"), Path("data/synth_layers_train/training")
mix, n_layers, n_slanted = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
link(streets, mix / "training", "s", 0, 1460)
link(layers, mix / "training", "l", 0, n_layers)
if n_slanted:
    link(Path("data/slanted_train/training"), mix / "training", "p", 0, n_slanted)
link(streets, Path("data/tune_streets/training"), "", 1460, 1500)
link(layers, Path("data/tune_layers/training"), "", 960, 1000)
for d in (mix, Path("data/tune_streets"), Path("data/tune_layers")):
    print(f"{d}: {len(list((d / 'training' / 'image_2').glob('*_10.png')))} scenes")
PY
