#!/usr/bin/env bash
# Rebuild the shared weights of the two large CAD parts of the shared models folder (fandisk obj_000001,
# cycloidal gear obj_000005) from nothing: their four training sets, the detector, MEC-Net, one weights file.
# The defaults make the weights of the `fandisk48` benchmark (benchmarks/manifests/fandisk48.toml):
# $S/run_shared39d/shared39d.pt. Every step is resumable: rerun the script after an interruption and it skips
# finished training sets and resumes the networks from their checkpoints (budgets are totals, as with
# `activepose train --resume`).
#
#   benchmarks/train_cad.sh                       # shared39d: detector 70 min, MEC-Net 60 min (native bf16 CPU)
#   NAME=small DET_MIN=40 MEC_MIN=30 benchmarks/train_cad.sh
#
# Environment (all optional):
#   S           cache folder of the training sets and runs (default ~/.cache/activepose/net/shared)
#   MODELS      folder of the CAD models (default ../shared/models)
#   NAME        weights label; the file is $S/run_$NAME/$NAME.pt (default shared39d)
#   DET_MIN     detector budget, minutes (default 70)
#   MEC_MIN     MEC-Net budget, minutes (default 60)
#   DET_LAYERS  detector blocks per stage, A,B,C,D (default 2,2,2,2; empty: the built-in detector's)
set -euo pipefail
S=${S:-$HOME/.cache/activepose/net/shared}
MODELS=${MODELS:-../shared/models}
NAME=${NAME:-shared39d}
DET_MIN=${DET_MIN:-70}
MEC_MIN=${MEC_MIN:-60}
DET_LAYERS=${DET_LAYERS-2,2,2,2}
RUN=$S/run_$NAME
mkdir -p "$S" "$RUN"

# The four sets: 60 bins of each part twice (seeds 30i and 32i), 8 views, random materials.
L=""
for spec in 1:301:train_1 5:305:train_5 1:321:train_1b 5:325:train_5b; do
  IFS=: read -r i seed dir <<<"$spec"
  L="$L $S/$dir"
  if [[ -f $S/$dir/.complete ]]; then continue; fi
  activepose synth --model "$MODELS/obj_00000$i.ply" --scenes 60 --views 8 --parts 10-20 --material random \
    --seed "$seed" --out "$S/$dir" --workers 2 --overwrite
  touch "$S/$dir/.complete"
done

resume() { [[ -f $RUN/$1.pt ]] && echo --resume || true; }
layers=()
if [[ -n $DET_LAYERS ]]; then layers=(--detector-layers "$DET_LAYERS"); fi
# shellcheck disable=SC2086  # $L is a list of folders
activepose train --data $L --out "$RUN" --net detector --init builtin --detector-minutes "$DET_MIN" \
  --detector-scale 0.75 --detector-crop 192 "${layers[@]}" $(resume detector)
# shellcheck disable=SC2086
activepose train --data $L --out "$RUN" --net mecnet --init generic --vote-point centroid \
  --mecnet-minutes "$MEC_MIN" $(resume mecnet) --export "$RUN/$NAME.pt"
echo "$RUN/$NAME.pt"
