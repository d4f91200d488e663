//! `ptbc bench`: the performance figures of the README, reproducible with one command —
//! expression and step-function cost, the in-process reference, and the multi-process network
//! for several N (exchange rounds/s, steps/s, start-up, CPU use).

use crate::error::BadInput;
use crate::stdout::outln;
use anyhow::{Context, Result, anyhow};
use ptbc_numerics::results::WaitStats;
use ptbc_numerics::scenario::{EdgeSpec, NetworkSection, PAPER_EXAMPLE, ScenarioFile};
use ptbc_numerics::simulate::{run_grid, simulate};
use ptbc_numerics::{Clock, Scenario, StepKind};
use ptbc_runtime::wait_args::WaitKind;
use rustix::process::{Pid, Signal, kill_process};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

/// Network sizes: a comma-separated list, or `none`.
#[derive(Debug, Clone)]
pub struct Sizes(pub Vec<usize>);

fn parse_sizes(s: &str) -> Result<Sizes, String> {
    let s = s.trim();
    if s.is_empty() || s == "none" {
        return Ok(Sizes(Vec::new()));
    }
    s.split(',')
        .map(|p| match p.trim().parse::<usize>() {
            Ok(n) if n >= 2 => Ok(n),
            Ok(n) => Err(format!("{n}: a network needs at least 2 agents")),
            Err(_) => Err(format!("{p:?} is not a number of agents")),
        })
        .collect::<Result<_, _>>()
        .map(Sizes)
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Network sizes for the multi-process runs (comma separated), or `none` to skip them.
    #[arg(long, default_value = "10,50,100", value_parser = parse_sizes)]
    pub agents: Sizes,
    /// Busy-loop threads to run beside each network run (the contended-machine case).
    #[arg(long, default_value_t = 0)]
    pub hogs: usize,
    /// Also measure idle CPU: stop agent 1 for 2 s in the middle of a run and measure the CPU
    /// the other processes use while they wait.
    #[arg(long)]
    pub idle: bool,
    /// Repetitions of each measurement (min, median and max are reported).
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
    /// Wait strategies for the network runs (comma separated: block, spin-block, yield).
    #[arg(long, value_enum, default_value = "spin-block", value_delimiter = ',')]
    pub wait: Vec<WaitKind>,
    /// Simulated end time of the network runs for N > 10 (N = 10 runs the paper example to t = 10).
    #[arg(long, default_value_t = 10.0)]
    pub t_end: f64,
    /// Directory for scratch results and bench.json.
    #[arg(long, default_value = "results/bench")]
    pub out: PathBuf,
    /// Print the figures as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Serialize)]
struct Micro {
    expression_eval_ns: f64,
    agent_stage_ns: f64,
    reference_grid_s: f64,
    simulate_s: f64,
    simulate_steps: usize,
    simulate_steps_per_s: f64,
}

#[derive(Debug, Serialize)]
struct NetFigure {
    agents: usize,
    wait: String,
    wall_s: f64,
    startup_s: f64,
    run_phase_s: f64,
    steps: u64,
    exchange_rounds: u64,
    rounds_per_s: f64,
    steps_per_s: f64,
    cpu_cores_used: f64,
    /// The waits of the run as its summary counts them.
    waits: Option<WaitStats>,
}

impl NetFigure {
    /// Which regime the run was in: the coordinator's choice (time in each, for `spin-block`),
    /// and the agents' waits that had to wait: answered while polling, blocked after polling,
    /// blocked without.
    fn regime(&self) -> String {
        let Some(w) = &self.waits else {
            return "regime unknown".into();
        };
        let a = &w.agents;
        let chosen = w.regime.as_ref().map_or(String::new(), |r| {
            format!(
                "poll {:.2} s / block {:.2} s, {} switches, ended {}; ",
                r.poll_s, r.block_s, r.switches, r.last
            )
        });
        format!(
            "{chosen}agent waits: {:.0} % of {} answered polling, {} blocked after polling, {} without",
            a.polled_share() * 100.0,
            a.waits(),
            a.polled_then_blocked,
            a.blocked_unpolled,
        )
    }
}

/// min / median / max of one figure over the repeats.
#[derive(Debug, Serialize)]
struct Spread {
    min: f64,
    median: f64,
    max: f64,
}

impl Spread {
    fn of(mut v: Vec<f64>) -> Self {
        v.sort_by(f64::total_cmp);
        Self {
            min: v.first().copied().unwrap_or(f64::NAN),
            median: v.get(v.len() / 2).copied().unwrap_or(f64::NAN),
            max: v.last().copied().unwrap_or(f64::NAN),
        }
    }
}

/// The repeats of one network size and wait strategy.
#[derive(Debug, Serialize)]
struct NetGroup {
    agents: usize,
    wait: String,
    rounds_per_s: Spread,
    startup_s: Spread,
    /// Every run, in the order they ran.
    runs: Vec<NetFigure>,
}

#[derive(Debug, Serialize)]
struct IdleFigure {
    agents: usize,
    wait: String,
    /// CPU cores the coordinator and the other agents used while agent 1 was stopped.
    cores_used_while_waiting: f64,
    stopped_s: f64,
}

#[derive(Debug, Serialize)]
struct Report {
    machine: String,
    hogs: usize,
    micro: Micro,
    network: Vec<NetGroup>,
    idle: Vec<IdleFigure>,
}

/// Busy loops on threads of this process, for as long as the value lives.
struct Hogs {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Hogs {
    fn start(k: usize) -> Self {
        use std::sync::atomic::{AtomicBool, Ordering};
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let threads = (0..k)
            .map(|_| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let mut x = 0u64;
                    while !stop.load(Ordering::Relaxed) {
                        x = std::hint::black_box(x.wrapping_add(1));
                    }
                })
            })
            .collect();
        Self { stop, threads }
    }
}

impl Drop for Hogs {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// utime + stime of a process, in seconds.
fn process_cpu_s(pid: u32) -> Option<f64> {
    let stat = ptbc_runtime::procfs::stat(pid)?;
    // SAFETY: sysconf has no preconditions.
    let tick = rustix::param::clock_ticks_per_second().max(1) as f64;
    Some((stat.utime + stat.stime) as f64 / tick)
}

/// Pids of the processes of run `run` (coordinator and agents), with the agent number (0 for
/// the coordinator), found by their command lines.
fn run_processes(run: &str) -> Vec<(u32, usize)> {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for e in dir.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
            continue;
        };
        let args: Vec<&[u8]> = cmd.split(|&b| b == 0).collect();
        let has = |k: &str, v: &str| {
            args.windows(2)
                .any(|w| w[0] == k.as_bytes() && w[1] == v.as_bytes())
        };
        if !has("--run-id", run) {
            continue;
        }
        let agent = args
            .windows(2)
            .find(|w| w[0] == b"--agent")
            .and_then(|w| std::str::from_utf8(w[1]).ok()?.parse().ok())
            .unwrap_or(0);
        out.push((pid, agent));
    }
    out
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cores} cores, {cpu}")
}

fn micro(repeat: usize, out: &Path) -> Result<Micro> {
    let scenario = Scenario::paper_example()?;
    // The steps `ptbc simulate` takes (solver.tolerance), chosen before any timing.
    let clock = Clock::new(&scenario)?;
    let (scenario, clock) = ptbc_numerics::simulate::choose_steps(&scenario, clock, || false)?;
    // Expression evaluation: f(x) of the paper, one call = all three components.
    let f = &scenario.dynamics;
    let mut x = [0.3, -1.2, 2.5];
    let mut outv = [0.0; 3];
    let mut scratch = vec![0.0; f.scratch_len()];
    let calls = 2_000_000;
    let t = Instant::now();
    for k in 0..calls {
        x[0] = (k & 1023) as f64 * 1e-3;
        f.eval_into(&x, &mut outv, &mut scratch);
        std::hint::black_box(&outv);
    }
    let expression_eval_ns = t.elapsed().as_nanos() as f64 / calls as f64;

    // The in-process reference without files; one agent stage (derivative, telemetry on
    // stage 0, stage update) is its time over all agent stages. Stepping one state over and
    // over instead drifts into subnormal numbers and measures three times slower.
    let reference_grid_s = median(
        (0..repeat.max(1))
            .map(|_| {
                let t = Instant::now();
                let _ = run_grid(&scenario, &clock, |_, _, _| Ok(()));
                t.elapsed().as_secs_f64()
            })
            .collect(),
    );
    let stages: usize = clock
        .cursor()
        .map(|p| match p.entry.kind {
            StepKind::Step => scenario.solver.scheme.stages(),
            _ => 1,
        })
        .sum();
    let agent_stage_ns = reference_grid_s * 1e9 / (stages * scenario.n_agents()) as f64;
    let dir = out.join("simulate");
    let mut times = Vec::new();
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        // The library call, as `ptbc simulate --no-plots` does it: the figures are measured
        // by their own tests, not here.
        simulate(&scenario, &clock, &dir, |_| {}, || false)?;
        times.push(t.elapsed().as_secs_f64());
    }
    let simulate_s = median(times);
    Ok(Micro {
        expression_eval_ns,
        agent_stage_ns,
        reference_grid_s,
        simulate_s,
        simulate_steps: clock.steps(),
        simulate_steps_per_s: clock.steps() as f64 / simulate_s,
    })
}

/// The paper's dynamics on a degree-3 graph: a ring with chords i – i + N/2, split into two
/// halves with antagonistic edges between them.
fn degree3_scenario(n: usize, t_end: f64) -> Result<ScenarioFile> {
    let mut file: ScenarioFile = toml::from_str(PAPER_EXAMPLE).context("embedded scenario")?;
    let half = n / 2;
    let group = |i: usize| if i < half { 1i64 } else { -1 };
    let mut edges = Vec::new();
    let mut seen = std::collections::HashSet::new();
    let mut add = |a: usize, b: usize| {
        let key = (a.min(b), a.max(b));
        if a != b && seen.insert(key) {
            edges.push(EdgeSpec {
                between: [key.0 + 1, key.1 + 1],
                weight: 1.0,
                sign: Some(group(key.0) * group(key.1)),
            });
        }
    };
    for i in 0..n {
        add(i, (i + 1) % n);
        if i < half {
            add(i, i + half);
        }
    }
    file.name = format!("degree3-{n}");
    file.network = NetworkSection {
        agents: n,
        groups: None,
        edges,
    };
    file.solver.t_end = t_end;
    file.solver.checkpoints.retain(|&t| t <= t_end);
    Ok(file)
}

/// CPU seconds of the waited-for children of this process (nix: rustix has no getrusage).
fn children_cpu_s() -> f64 {
    use nix::sys::resource::{UsageWho, getrusage};
    let tv = |t: nix::sys::time::TimeVal| t.tv_sec() as f64 + t.tv_usec() as f64 * 1e-6;
    getrusage(UsageWho::RUSAGE_CHILDREN).map_or(0.0, |u| tv(u.user_time()) + tv(u.system_time()))
}

/// `ptbc run` for N agents: the paper example for N = 10, else the degree-3 graph to `t_end`.
fn run_command(n: usize, wait: WaitKind, t_end: f64, out: &Path, dir: &Path) -> Result<Command> {
    let exe = std::env::current_exe()?;
    let mut cmd = Command::new(&exe);
    cmd.arg("run");
    if n != 10 {
        let scenario_path = out.join(format!("degree3-{n}.toml"));
        let file = degree3_scenario(n, t_end)?;
        std::fs::write(&scenario_path, toml::to_string(&file)?)?;
        cmd.arg(&scenario_path);
    }
    // The directories are bench's scratch: a ptbc of another version (or a changed
    // scenario) may have left them, and they are replaced without asking.
    cmd.arg("--out")
        .arg(dir)
        .arg("--force")
        .arg("--quiet")
        .arg("--no-plots")
        .arg("--wait")
        .arg(wait.name())
        .stdin(Stdio::null())
        .stdout(Stdio::null());
    Ok(cmd)
}

/// Stops agent 1 for `IDLE_STOP` once the run is going and measures the CPU the others use
/// meanwhile: after the spin budget everyone should block.
fn idle(n: usize, wait: WaitKind, t_end: f64, out: &Path) -> Result<IdleFigure> {
    const IDLE_STOP: Duration = Duration::from_secs(2);
    // Blocking takes at most the spin budget, but the first wait after the stop may still be
    // in its polling phase: measure after a short settling time.
    const SETTLE: Duration = Duration::from_millis(300);
    let dir = out.join(format!("idle-{n}-{wait}"));
    let _ = std::fs::remove_dir_all(&dir);
    let mut child = run_command(n, wait, t_end.max(3.0), out, &dir)?
        .spawn()
        .context("running ptbc run")?;
    let result = (|| -> Result<IdleFigure> {
        let deadline = Instant::now() + Duration::from_secs(120);
        // Running once metrics rows come in.
        let run = loop {
            if Instant::now() > deadline {
                return Err(anyhow!("N = {n}: the run did not get going within 120 s"));
            }
            let rows =
                std::fs::read_to_string(dir.join("metrics.csv")).map_or(0, |t| t.lines().count());
            let id = std::fs::read_to_string(dir.join("run.json"))
                .ok()
                .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
                .and_then(|v| v["run_id"].as_str().map(str::to_owned));
            if rows > 50
                && let Some(id) = id
            {
                break id;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let procs = run_processes(&run);
        let victim = procs
            .iter()
            .find(|p| p.1 == 1)
            .map(|p| p.0)
            .ok_or_else(|| anyhow!("agent 1 of run {run} not found"))?;
        let others: Vec<u32> = procs.iter().filter(|p| p.1 != 1).map(|p| p.0).collect();
        let victim = Pid::from_raw(victim as i32).ok_or_else(|| anyhow!("agent 1 has pid 0"))?;
        let _ = kill_process(victim, Signal::STOP);
        std::thread::sleep(SETTLE);
        let cpu = |pids: &[u32]| pids.iter().filter_map(|&p| process_cpu_s(p)).sum::<f64>();
        let before = cpu(&others);
        let t = Instant::now();
        std::thread::sleep(IDLE_STOP - SETTLE);
        let used = cpu(&others) - before;
        let stopped_s = t.elapsed().as_secs_f64();
        let _ = kill_process(victim, Signal::CONT);
        Ok(IdleFigure {
            agents: n,
            wait: wait.name().to_string(),
            cores_used_while_waiting: used / stopped_s,
            stopped_s,
        })
    })();
    let status = child.wait().context("waiting for ptbc run")?;
    let figure = result?;
    if !status.success() {
        return Err(anyhow!(
            "ptbc run for N = {n} (idle measurement) failed ({status})"
        ));
    }
    Ok(figure)
}

fn network(n: usize, wait: WaitKind, t_end: f64, out: &Path) -> Result<NetFigure> {
    let dir = out.join(format!("run-{n}-{wait}"));
    let mut cmd = run_command(n, wait, t_end, out, &dir)?;
    let cpu0 = children_cpu_s();
    let t = Instant::now();
    let status = cmd.status().context("running ptbc run")?;
    let wall_s = t.elapsed().as_secs_f64();
    let cpu = children_cpu_s() - cpu0;
    if !status.success() {
        return Err(anyhow!("ptbc run for N = {n} failed ({status})"));
    }
    let text = std::fs::read_to_string(dir.join("summary.json"))?;
    let s: serde_json::Value = serde_json::from_str(&text)?;
    let e = &s["execution"];
    let run_phase_s = e["run_phase_s"].as_f64().unwrap_or(f64::NAN);
    let rounds = e["exchange_rounds"].as_u64().unwrap_or(0);
    let steps = s["steps"].as_u64().unwrap_or(0);
    Ok(NetFigure {
        agents: n,
        wait: wait.name().to_string(),
        wall_s,
        startup_s: e["startup_s"].as_f64().unwrap_or(f64::NAN),
        run_phase_s,
        steps,
        exchange_rounds: rounds,
        rounds_per_s: rounds as f64 / run_phase_s,
        steps_per_s: steps as f64 / run_phase_s,
        cpu_cores_used: cpu / wall_s,
        waits: serde_json::from_value(e["waits"].clone()).ok(),
    })
}

fn print_run(f: &NetFigure) {
    outln!(
        "{:>5} {:>10} {:>8.2} {:>9.2} {:>9.2} {:>11.0} {:>9.0} {:>6.2}  {}",
        f.agents,
        f.wait,
        f.wall_s,
        f.startup_s,
        f.run_phase_s,
        f.rounds_per_s,
        f.steps_per_s,
        f.cpu_cores_used,
        f.regime()
    );
}

/// `repeat` runs of N agents with `wait`, each printed as it ends, then their spread.
fn network_group(n: usize, wait: WaitKind, args: &BenchArgs) -> Result<NetGroup> {
    let mut runs = Vec::with_capacity(args.repeat);
    for _ in 0..args.repeat {
        let f = network(n, wait, args.t_end, &args.out)?;
        if !args.json {
            print_run(&f);
        }
        runs.push(f);
        std::thread::sleep(Duration::from_millis(100));
    }
    let group = NetGroup {
        agents: n,
        wait: wait.name().to_string(),
        rounds_per_s: Spread::of(runs.iter().map(|r| r.rounds_per_s).collect()),
        startup_s: Spread::of(runs.iter().map(|r| r.startup_s).collect()),
        runs,
    };
    if !args.json {
        let (r, s) = (&group.rounds_per_s, &group.startup_s);
        outln!(
            "{:>5} {:>10} rounds/s min {:.0} / median {:.0} / max {:.0}; start-up s {:.2} / {:.2} / {:.2} ({} runs)",
            n,
            group.wait,
            r.min,
            r.median,
            r.max,
            s.min,
            s.median,
            s.max,
            group.runs.len()
        );
    }
    Ok(group)
}

pub fn bench(args: BenchArgs) -> Result<ExitCode> {
    if args.repeat == 0 {
        return Err(BadInput("--repeat must be at least 1".into()).into());
    }
    std::fs::create_dir_all(&args.out)
        .map_err(|e| BadInput(format!("--out {}: {e}", args.out.display())))?;
    let micro = micro(args.repeat, &args.out)?;
    if !args.json {
        outln!("machine: {}", machine());
        outln!(
            "expression f(x) (3 components): {:.1} ns   agent stage: {:.0} ns   reference grid (no files): {:.3} s   simulate (with files): {:.3} s, {} steps, {:.0} steps/s",
            micro.expression_eval_ns,
            micro.agent_stage_ns,
            micro.reference_grid_s,
            micro.simulate_s,
            micro.simulate_steps,
            micro.simulate_steps_per_s
        );
        outln!(
            "{:>5} {:>10} {:>8} {:>9} {:>9} {:>11} {:>9} {:>6}  regime",
            "N",
            "wait",
            "wall s",
            "start s",
            "run s",
            "rounds/s",
            "steps/s",
            "cores"
        );
    }
    let mut figures = Vec::new();
    let mut idles = Vec::new();
    let hogs = (args.hogs > 0).then(|| Hogs::start(args.hogs));
    if args.hogs > 0 && !args.json {
        outln!("with {} busy-loop threads beside every run", args.hogs);
    }
    for &n in &args.agents.0 {
        for wait in &args.wait {
            figures.push(network_group(n, *wait, &args)?);
        }
    }
    if args.idle {
        for &n in &args.agents.0 {
            for wait in &args.wait {
                let f = idle(n, *wait, args.t_end, &args.out)?;
                if !args.json {
                    outln!(
                        "idle: N = {:>4} {:>10}: agent 1 stopped for {:.1} s, the others used {:.3} cores",
                        f.agents,
                        f.wait,
                        f.stopped_s,
                        f.cores_used_while_waiting
                    );
                }
                idles.push(f);
            }
        }
    }
    drop(hogs);
    let report = Report {
        machine: machine(),
        hogs: args.hogs,
        micro,
        network: figures,
        idle: idles,
    };
    let json = serde_json::to_string_pretty(&report)?;
    std::fs::write(args.out.join("bench.json"), &json)?;
    if args.json {
        outln!("{json}");
    }
    Ok(ExitCode::SUCCESS)
}
