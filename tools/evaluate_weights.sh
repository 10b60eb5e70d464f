#!/usr/bin/env bash
# The evaluation behind the README results table and ds_registration/weights/MODEL_CARD.md.
# Needs the research data (../shared/data or $DS_REGISTRATION_DATA); outputs under results/eval/ (never commit them).
set -euo pipefail
W=${1:-shipped}
ds-registration evaluate --dataset faust_r --weights "$W"                      # trained
ds-registration evaluate --dataset faust_r --weights none                      # untrained mode
ds-registration evaluate --dataset faust_r --weights "$W" --pairs 12 --adapt-steps 10 --out results/eval/faust_r-adapt10
ds-registration evaluate --dataset scape --weights "$W"                        # trained on FAUST, tested on SCAPE
ds-registration evaluate --dataset scape --weights none
ds-registration evaluate --dataset faust_r_anisotropic --weights "$W"
