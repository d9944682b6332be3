#!/usr/bin/env bash
# The README's step-by-step table of the game method: written-track accuracy of each step.
#   bash scripts/game_ablation.sh CACHE_DIR [DATASETS_DIR]
# CACHE_DIR/<scene>/features.db as scripts/benchmark.py --cache_dir leaves them.
set -euo pipefail
cache=${1:?features cache folder}
datasets=${2:-$(dirname "$0")/../../shared/datasets}
old="Game.epipolar_gate=0 Game.sigma_a=0.5 Game.max_effective_distance_short=0.6"
previous="$old Game.payoff=distance Game.sigma_a=0.15 Game.max_effective_distance=0.25 Game.max_effective_distance_short=0.25 Game.query_share=0 Game.merge_overlapping=0 Game.withdraw_matched=1 Game.validation_neighbors=16"
ratio="$old Game.max_effective_distance=0.6 Game.query_share=0 Game.merge_overlapping=0 Game.withdraw_matched=1 Game.validation_neighbors=16"
query="$old Game.max_effective_distance=0.6 Game.merge_overlapping=0 Game.withdraw_matched=1"
merged="$old Game.max_effective_distance=0.6"
bound="$old Game.max_effective_distance=0.7"
gate="Game.sigma_a=0.5 Game.max_effective_distance=0.7 Game.max_effective_distance_short=0.6"
defaults=""
for scene in fountain-P11 Herz-Jesus-P8 templeSparseRing dinoSparseRing; do
  for step in previous ratio query merged bound gate defaults; do
    args=()
    for option in ${!step}; do args+=(--option "$option"); done
    echo -n "$scene $step "
    python "$(dirname "$0")/track_accuracy.py" --database "$cache/$scene/features.db" \
      --ground_truth "$datasets/$scene/gt_colmap" --method game "${args[@]}"
  done
done
