# Shared by the history ablations' train.sh and evaluate.sh (rows 41, 59, 61, 62, 67 and row67/screen), sourced
# from the repository root. Each row sets, before sourcing:
#   ABL_CONFIG  the configuration every run starts from (the committed config.toml of the
#               row's own run, so the script trains that row after configs/default.toml moves on)
#   ABL_RUNS    the folder the runs go to (runs/ablationNN; RUNS overrides it when evaluating)
# and then calls `train NAME SEED H [--set ...]` and `evaluate HERE PREFIX DEFAULT_H
# DEFAULT_RUN SEED...`.
bin=${BIN:-target/release}
abl=docs/results/eval/ablation-final
# H = 10 reads the three demonstration files replayed at history 10 (default/demos/,
# row38/demos/), which cut back to H = 5 are the default's rows to the bit (row38/check_cut.py).
h10=(--set ppo.demonstrations.file=$abl/default/demos/recipe-s1-seed7200001-h10.safetensors.gz
  --set "ppo.demonstrations.more_files=[\"$abl/default/demos/bcbig05-s1-seed7400001-h10.safetensors.gz\",\"$abl/row38/demos/track-s1-seed7600001-h10.safetensors.gz\"]")

# train NAME SEED H [--set ...]: one 8 M env-step run from ABL_CONFIG, one update thread.
train() {
  local name=$1 seed=$2 h=$3
  shift 3
  mkdir -p "$ABL_RUNS"
  "$bin/roverfly-learner" --local --config "$ABL_CONFIG" --runs-dir "$ABL_RUNS" \
    --set run_name="$name" \
    --set seed="$seed" --set ppo.threads=1 --set env.observation.history="$h" "$@" --quiet \
    > "$ABL_RUNS/$name.log" 2>&1
}

# evaluate HERE PREFIX DEFAULT_H DEFAULT_RUN SEED...: for each training seed s, the four
# policies (H = 0, 1, 5, 10; each at its last checkpoint; H = DEFAULT_H is DEFAULT_RUN with
# every %s replaced by s, the others $RUNS/${PREFIX}h<H>-s<s>) fly the same 32 unseen tracking
# references at each end of the payload domain (seed 9000001) into HERE/seed<s>, and every
# policy but the default's flies the study's 1 000 held-out starts per condition (seed 7300001,
# 4 s) into HERE/heldout/ (the default's held-out figures are the study's). THREADS sets the
# evaluator's threads (default 1). What is kept: reports and summaries, every episode gzipped.
evaluate() {
  local here=$1 prefix=$2 default_h=$3 default_run=$4
  shift 4
  local runs=${RUNS:-$ABL_RUNS} s h
  local seeds=("$@")
  [ ${#seeds[@]} -gt 0 ] || seeds=(1 2)
  for s in "${seeds[@]}"; do
    local policies=()
    for h in 0 1 5 10; do
      if [ "$h" = "$default_h" ]; then
        policies+=("${default_run//%s/$s}")
      else
        policies+=("$runs/${prefix}h$h-s$s")
      fi
    done
    "$bin/roverfly-eval" ablation "${policies[@]}" \
      --episodes 32 --threads "${THREADS:-1}" --quiet --out "$here/seed$s"
    for h in 0 1 5 10; do
      [ "$h" = "$default_h" ] && continue
      "$bin/roverfly-eval" run "$runs/${prefix}h$h-s$s" --suites tracking --episodes 1000 \
        --tracking-seconds 4 --seed 7300001 --threads "${THREADS:-1}" --quiet \
        --out "$here/heldout/${prefix}h$h-s$s"
    done
  done
  tidy "$here/seed"* "$here/heldout"
}

# tidy DIR...: what is kept of an evaluation, reports and summaries with every episode gzipped.
tidy() {
  find "$@" -name episodes.csv -exec gzip -f {} + 2>/dev/null || true
  find "$@" \( -name results.json -o -name '*.png' \) -delete 2>/dev/null || true
}
