#!/usr/bin/env bash
# Benchmark of `ptbc run --hosts` (README "Several hosts"): rounds/s and wall time of the paper
# example and of N = 50 (tools/hosts-bench-n50.toml, the scenario of tests/tests/hosts.rs, to
# t = 1) on one host, on two emulated hosts, and on two hosts with 1 ms of delay added each way.
#
# The hosts are emulated as in tests/tests/hosts.rs: a network namespace each, joined by a veth
# pair, and per process a mount namespace with private /dev/shm and /tmp. The delay is
# target/release/ptbc-delay-relay in host A (forwards each chunk 1 ms after reading it, both
# ways), because this kernel has no sch_netem. "One host" runs `ptbc run` in host A alone.
#
# rounds/s = execution.exchange_rounds / execution.run_phase_s of summary.json (as `ptbc bench`
# counts them); wall = the whole `ptbc run`, start-up included. min / median / max of REPEAT.
#
# Usage (as root, after `cargo build --release --workspace`):
#   tools/hosts_bench.sh [REPEAT [SCENARIOS]]   # default 5 and "paper n50"; a Markdown table
set -euo pipefail

repeat=${1:-5}
scenarios=${2:-paper n50}
root=$(cd "$(dirname "$0")/.." && pwd)
target="$root/target"
bin="$target/release"
for b in ptbc ptbc-host ptbc-agent ptbc-coordinator ptbc-delay-relay; do
    [[ -x "$bin/$b" ]] || { echo "hosts_bench: $bin/$b missing: cargo build --release --workspace" >&2; exit 2; }
done
[[ $(id -u) == 0 ]] || { echo "hosts_bench: needs root (network and mount namespaces)" >&2; exit 2; }

tag=$$
a="ptbcbA$tag" b="ptbcbB$tag" va="pbva$tag" vb="pbvb$tag"
ip_a=10.214.$((tag % 250 + 1)).1 ip_b=10.214.$((tag % 250 + 1)).2
work="$target/hosts-bench"
export PTBC_HOST_SECRET="bench-$tag-$RANDOM$RANDOM"
daemon="" relay=""

cleanup() {
    for p in $daemon $relay; do kill "$p" 2>/dev/null || true; done
    for ns in "$a" "$b"; do
        for p in $(ip netns pids "$ns" 2>/dev/null); do kill -9 "$p" 2>/dev/null || true; done
        ip netns del "$ns" 2>/dev/null || true
    done
}
trap cleanup EXIT INT TERM

rm -rf "$work" && mkdir -p "$work"
ip netns add "$a" && ip netns add "$b"
ip link add "$va" netns "$a" type veth peer name "$vb" netns "$b"
ip -n "$a" addr add "$ip_a/24" dev "$va" && ip -n "$b" addr add "$ip_b/24" dev "$vb"
for ns in "$a" "$b"; do ip -n "$ns" link set lo up; done
ip -n "$a" link set "$va" up && ip -n "$b" link set "$vb" up

# A process of host NS: its network namespace, private /dev/shm and /tmp, the target dir kept.
on() {
    local ns=$1; shift
    env -u XDG_RUNTIME_DIR ip netns exec "$ns" unshare -m --propagation private sh -c \
        'keep="$1"; shift; mount --bind "$keep" /mnt && mount -t tmpfs tmpfs /dev/shm &&
         mount -t tmpfs tmpfs /tmp && mkdir -p "$keep" && mount --bind /mnt "$keep" && exec "$@"' \
        sh "$target" "$@"
}

wait_for() { # FILE TEXT
    for _ in $(seq 200); do grep -q "$2" "$1" 2>/dev/null && return 0; sleep 0.1; done
    echo "hosts_bench: timed out waiting for '$2' in $1" >&2; exit 1
}

on "$b" "$bin/ptbc" host --name B --listen "tcp/$ip_b:7447" >"$work/daemon.log" 2>&1 &
daemon=$!
wait_for "$work/daemon.log" "listening on"
ip netns exec "$a" "$bin/ptbc-delay-relay" 127.0.0.1:7448 "$ip_b:7447" 1 >"$work/relay.log" 2>&1 &
relay=$!
wait_for "$work/relay.log" "relaying"

hosts_file() { # FILE AGENTS_A AGENTS_B ENDPOINT_B
    printf '[[host]]\nname = "A"\nlauncher = true\nagents = [%s]\n\n[[host]]\nname = "B"\nendpoints = ["tcp/%s"]\nagents = [%s]\n' \
        "$2" "$4" "$3" >"$1"
}
hosts_file "$work/paper.toml" '"1-5"' '"6-10"' "$ip_b:7447"
hosts_file "$work/paper-delay.toml" '"1-5"' '"6-10"' 127.0.0.1:7448
hosts_file "$work/n50.toml" '"1-25"' '"26-50"' "$ip_b:7447"
hosts_file "$work/n50-delay.toml" '"1-25"' '"26-50"' 127.0.0.1:7448

spread() { # numbers on stdin -> "min / median / max"
    sort -g | awk '{v[NR]=$1} END {m = (NR % 2) ? v[(NR+1)/2] : (v[NR/2]+v[NR/2+1])/2;
        printf "%.0f / %.0f / %.0f", v[1], m, v[NR]}'
}
spread_s() { sort -g | awk '{v[NR]=$1} END {m = (NR % 2) ? v[(NR+1)/2] : (v[NR/2]+v[NR/2+1])/2;
        printf "%.2f / %.2f / %.2f", v[1], m, v[NR]}'; }

echo "| scenario | placement | exchange rounds | rounds/s min / median / max | wall s min / median / max |"
echo "|---|---|---:|---:|---:|"
for scen in $scenarios; do
    scenario=()
    [[ $scen == n50 ]] && scenario=("$root/tools/hosts-bench-n50.toml")
    for placement in one two two-delay; do
        rates="" walls="" rounds=""
        for k in $(seq "$repeat"); do
            out="$work/$scen-$placement-$k"
            args=(run "${scenario[@]}" --out "$out" --quiet)
            case $placement in
                two) args+=(--hosts "$work/$scen.toml") ;;
                two-delay) args+=(--hosts "$work/$scen-delay.toml") ;;
            esac
            t0=$(date +%s%N)
            on "$a" "$bin/ptbc" "${args[@]}" >"$out.log" 2>&1 || {
                echo "hosts_bench: ptbc ${args[*]} failed:" >&2; cat "$out.log" >&2; exit 1; }
            t1=$(date +%s%N)
            walls+="$(awk -v d=$((t1 - t0)) 'BEGIN {print d / 1e9}')"$'\n'
            rates+="$(jq '.execution.exchange_rounds / .execution.run_phase_s' "$out/summary.json")"$'\n'
            rounds=$(jq '.execution.exchange_rounds' "$out/summary.json")
            cmp -s "$out/metrics.csv" "$work/$scen-one-1/metrics.csv" || {
                echo "hosts_bench: $out/metrics.csv differs from the one-host run" >&2; exit 1; }
        done
        label=$([[ $scen == paper ]] && echo "paper example" || echo "N = 50 (to t = 1)")
        place=$(case $placement in one) echo "one host";; two) echo "two hosts";;
            two-delay) echo "two hosts, +1 ms each way";; esac)
        echo "| $label | $place | $rounds | $(printf '%s' "$rates" | spread) | $(printf '%s' "$walls" | spread_s) |"
    done
done
rm -rf "$work"
