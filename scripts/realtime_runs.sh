#!/usr/bin/env bash
# The runs behind the README's "The real-time runtime" table (docs/results/realtime): the UR5e's six
# scenarios, the inversion alone and the deep MPC, in simulated time and on the wall clock at 1 ms and
# 2 ms, with a 200 ms planner stall, and with 2 ms of actuator latency (the observer unaware of it and
# told it); the constraint scenarios g-i at 1 ms; then the concurrent-step benchmark. Run it alone on the machine (the wall-clock runs measure
# it): about 25 minutes on the 2-core CI machine. Then `python scripts/results_tables.py --write`.
set -euo pipefail
cd "$(dirname "$0")/.."
DMPC="${DMPC:-.venv/bin/dmpc}"
OUT=docs/results/realtime
RUN=(--scenarios a,b,c,d,e,f --controllers adaptive,deep-mpc)
uptime > "$OUT/load.txt"
"$DMPC" evaluate "${RUN[@]}" --out "$OUT/sim_1ms"
"$DMPC" evaluate "${RUN[@]}" --period 0.002 --out "$OUT/sim_2ms"
"$DMPC" evaluate "${RUN[@]}" --realtime --out "$OUT/realtime_1ms"
"$DMPC" evaluate "${RUN[@]}" --realtime --period 0.002 --out "$OUT/realtime_2ms"
"$DMPC" evaluate "${RUN[@]}" --realtime --stall 3:0.2 --out "$OUT/realtime_stall"
"$DMPC" evaluate --scenarios a,b,c,d,e,f --realtime --actuator-latency 0.002 \
    --config "$OUT/known_delay.toml" --controllers adaptive,deep-mpc,adaptive-known-delay,deep-mpc-known-delay \
    --out "$OUT/realtime_latency"
# the constraint scenarios at 1 ms: the limits, the payload's pick and the time scaling on the wall clock
"$DMPC" evaluate --scenarios g,h,i --controllers adaptive,deep-mpc --out "$OUT/sim_ghi"
"$DMPC" evaluate --scenarios g,h,i --controllers adaptive,deep-mpc --realtime --out "$OUT/realtime_ghi"
uptime >> "$OUT/load.txt"
"$DMPC" bench control --concurrent --json "$OUT/bench_control.json"
uptime >> "$OUT/load.txt"
