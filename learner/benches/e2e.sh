#!/bin/bash
# One end-to-end figure: a 30 s `roverfly-learner --local` run with ARGS (built first with
# `cargo build --release -p roverfly-learner`), then the means of its metrics.csv: env steps/s
# (charts/SPS), update and wait seconds per update. Run from the repository root on an idle
# machine; BENCHMARKS.md lists the configurations measured.
#   bash learner/benches/e2e.sh NAME [--set key=value ...]
name=$1; shift
R=${E2E_RUNS:-/tmp/e2e-runs}
rm -rf "${R:?}/$name"; mkdir -p "$R"
# CONFIG: the configuration (default configs/ppo.toml, the plain PPO recipe the figures in
# BENCHMARKS.md were measured on; configs/default.toml adds behaviour cloning).
timeout -s INT 30 target/release/roverfly-learner --local --config "${CONFIG:-configs/ppo.toml}" \
  --runs-dir "$R" --set run_name="$name" --quiet "$@" > "$R/$name.log" 2>&1
python3 - "$R/$name/metrics.csv" "$name" <<'PY'
import csv,sys
v={}
for r in csv.reader(open(sys.argv[1])):
    if len(r)==4 and r[0]!='step': v.setdefault(r[2],[]).append(float(r[3]))
m=lambda t: sum(v[t])/len(v[t]) if t in v else float('nan')
print(f"{sys.argv[2]}: SPS {m('charts/SPS'):.0f} update {1000*m('time/update_seconds'):.0f} ms wait {1000*m('time/wait_seconds'):.0f} ms updates {len(v.get('time/update_seconds',[]))}")
PY
