//! A run over two hosts emulated on this machine (issue 14): each host is a network namespace
//! (`ip netns`, joined by a veth pair with addresses the test picks) and, per process, a mount
//! namespace with a private tmpfs on /dev/shm and /tmp (`unshare -m`), so the hosts share
//! neither shared memory nor files. Host A runs `ptbc run --hosts` (coordinator, launcher and
//! its agents), host B `ptbc host`. The results equal `ptbc simulate` bit for bit; a wrong
//! secret is refused and the daemon keeps serving; with 1 ms of delay added each way on the
//! link (a user-space relay, `ptbc-delay-relay`: this kernel has no netem) the results are the
//! same and the rounds/s are printed; a killed daemon or a link taken down fails the run within
//! 10 s naming host B, and nothing is left in either namespace. With a third host C: on one
//! switch with A and B the results equal `ptbc simulate` too; where B and C cannot reach each
//! other the run fails at start-up saying so.
//!
//! Needs root and `ip`, `unshare`, `nsenter`; skipped (with a message) otherwise. Everything the test
//! creates is removed by a guard, also when it fails.

use ptbc_tests::*;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

const TIMEOUT: Duration = Duration::from_secs(240);
const SECRET: &str = "s3cret-of-the-test-run";

/// The tests share the machine's two cores; one pair of hosts at a time.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn have(tool: &str) -> bool {
    Command::new(tool)
        .arg("-V")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok()
        || Command::new(tool)
            .arg("--version")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok()
}

/// Why the test cannot run here, if it cannot.
fn unsupported() -> Option<String> {
    if !rustix::process::geteuid().is_root() {
        return Some("not root".into());
    }
    for tool in ["ip", "unshare", "nsenter"] {
        if !have(tool) {
            return Some(format!("no `{tool}`"));
        }
    }
    None
}

macro_rules! skip_unless_supported {
    () => {
        if let Some(why) = unsupported() {
            eprintln!("skipped: two emulated hosts need root, ip, unshare and nsenter ({why})");
            return;
        }
    };
}

fn sh(cmd: &str) -> Output {
    Command::new("sh")
        .arg("-c")
        .arg(cmd)
        .output()
        .unwrap_or_else(|e| panic!("sh -c {cmd}: {e}"))
}

/// The processes of network namespace `ns`.
fn self_pids(ns: &str) -> Vec<u32> {
    let out = sh(&format!("ip netns pids {ns}"));
    String::from_utf8_lossy(&out.stdout)
        .split_whitespace()
        .filter_map(|p| p.parse().ok())
        .collect()
}

/// No file of any run in the /dev/shm and /tmp of the daemon `pid` of host `name` (`-xdev`: the
/// tmpfs mounts themselves, not the target directory bound into them).
fn assert_no_run_files(pid: u32, name: &str) {
    let out = sh(&format!(
        "nsenter -t {pid} -m -- find /dev/shm /tmp -xdev -name 'ptbc_*'"
    ));
    let files = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(files.trim().is_empty(), "host {name} kept files: {files}");
}

fn sh_ok(cmd: &str) {
    let out = sh(cmd);
    assert!(
        out.status.success(),
        "{cmd} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Two network namespaces joined by a veth pair; removed (with every process in them) on drop.
struct Hosts {
    a: String,
    b: String,
    veth_a: String,
    ip_a: String,
    ip_b: String,
    daemon: Option<Child>,
    /// The delaying relay on A's side of the link, when a test added delay.
    relay: Option<Child>,
    /// A third host, C, when a test added one ([`Hosts::add_c`]).
    c: Option<Third>,
    dir: PathBuf,
}

/// Host C: its namespace, address and daemon.
struct Third {
    ns: String,
    ip: String,
    daemon: Option<Child>,
}

impl Hosts {
    fn new() -> Self {
        static COUNTER: AtomicUsize = AtomicUsize::new(0);
        let k = COUNTER.fetch_add(1, Ordering::Relaxed);
        let tag = format!("{}{k}", std::process::id() % 100_000);
        let octet = (std::process::id() as usize * 7 + k) % 250 + 1;
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("hosts-{tag}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("test dir");
        let h = Self {
            a: format!("ptbcA{tag}"),
            b: format!("ptbcB{tag}"),
            veth_a: format!("pva{tag}"),
            ip_a: format!("10.213.{octet}.1"),
            ip_b: format!("10.213.{octet}.2"),
            daemon: None,
            relay: None,
            c: None,
            dir,
        };
        let vb = format!("pvb{tag}");
        sh_ok(&format!("ip netns add {} && ip netns add {}", h.a, h.b));
        sh_ok(&format!(
            "ip link add {va} netns {a} type veth peer name {vb} netns {b} && \
             ip -n {a} addr add {ipa}/24 dev {va} && ip -n {b} addr add {ipb}/24 dev {vb} && \
             ip -n {a} link set {va} up && ip -n {b} link set {vb} up && \
             ip -n {a} link set lo up && ip -n {b} link set lo up",
            va = h.veth_a,
            a = h.a,
            b = h.b,
            ipa = h.ip_a,
            ipb = h.ip_b
        ));
        h
    }

    /// `cmd` as a process of host `ns`: its network namespace, a mount namespace of its own with
    /// private /dev/shm and /tmp, and no XDG_RUNTIME_DIR (the iceoryx2 root then lies in /dev/shm).
    /// The build's target directory (the binaries and this test's files) stays visible at its
    /// path even when it lies under /tmp, as in a clone made there: it is bound to /mnt before
    /// the tmpfs covers /tmp and bound back after (all inside the private mount namespace).
    fn command(&self, ns: &str, program: &Path, args: &[&str]) -> Command {
        let target = Path::new(env!("CARGO_TARGET_TMPDIR"))
            .parent()
            .expect("CARGO_TARGET_TMPDIR has a parent");
        let mut c = Command::new("ip");
        c.args([
            "netns",
            "exec",
            ns,
            "unshare",
            "-m",
            "--propagation",
            "private",
        ])
        .args([
            "sh",
            "-c",
            "keep=\"$1\"; shift; mount --bind \"$keep\" /mnt && \
             mount -t tmpfs tmpfs /dev/shm && mount -t tmpfs tmpfs /tmp && \
             mkdir -p \"$keep\" && mount --bind /mnt \"$keep\" && exec \"$@\"",
            "sh",
        ])
        .arg(target)
        .arg(program)
        .args(args)
        .env_remove("XDG_RUNTIME_DIR")
        .env("PTBC_HOST_SECRET", SECRET);
        c
    }

    fn hosts_file(&self, agents_a: &str, agents_b: &str) -> PathBuf {
        self.hosts_file_via(agents_a, agents_b, &format!("{}:7447", self.ip_b))
    }

    /// A hosts file whose endpoint of B is `b_addr` (B's own, or the relay's in front of it).
    fn hosts_file_via(&self, agents_a: &str, agents_b: &str, b_addr: &str) -> PathBuf {
        let path = self.dir.join("hosts.toml");
        std::fs::write(
            &path,
            format!(
                "[[host]]\nname = \"A\"\nlauncher = true\nagents = [{agents_a}]\n\n\
                 [[host]]\nname = \"B\"\nendpoints = [\"tcp/{b_addr}\"]\nagents = [{agents_b}]\n"
            ),
        )
        .expect("hosts file");
        path
    }

    /// Starts [`ptbc-delay-relay`](../src/bin/ptbc-delay-relay.rs) in A, on A's loopback,
    /// forwarding to B's daemon with `delay_ms` per chunk and direction; returns its address.
    /// Every byte between the hosts then crosses the veth through it, delayed.
    fn start_relay(&mut self, delay_ms: f64) -> String {
        let listen = "127.0.0.1:7448".to_string();
        let log = self.dir.join("relay.log");
        let child = Command::new("ip")
            .args(["netns", "exec", &self.a])
            .arg(env!("CARGO_BIN_EXE_ptbc-delay-relay"))
            .args([
                &listen,
                &format!("{}:7447", self.ip_b),
                &delay_ms.to_string(),
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::from(std::fs::File::create(&log).expect("log")))
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn ptbc-delay-relay");
        self.relay = Some(child);
        net::wait_for("the relay to listen", Duration::from_secs(10), || {
            std::fs::read_to_string(&log).is_ok_and(|s| s.contains("relaying"))
        });
        listen
    }

    fn stop_relay(&mut self) {
        if let Some(mut r) = self.relay.take() {
            let _ = r.kill();
            let _ = r.wait();
        }
    }

    /// Starts `ptbc host` on B with `secret` and waits until it listens.
    fn start_daemon(&mut self, secret: &str) {
        let (b, ip_b) = (self.b.clone(), self.ip_b.clone());
        self.daemon = Some(self.spawn_daemon(&b, "B", &ip_b, secret));
    }

    /// `ptbc host --name NAME` in namespace `ns`, listening on `ip`:7447, its log in
    /// `daemon.log` (B) or `daemon-NAME.log`; waits until it listens.
    fn spawn_daemon(&self, ns: &str, name: &str, ip: &str, secret: &str) -> Child {
        let listen = format!("tcp/{ip}:7447");
        let mut cmd = self.command(
            ns,
            &bin("ptbc"),
            &["host", "--name", name, "--listen", &listen],
        );
        let log = self.dir.join(if name == "B" {
            "daemon.log".to_string()
        } else {
            format!("daemon-{name}.log")
        });
        cmd.env("PTBC_HOST_SECRET", secret)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::from(std::fs::File::create(&log).expect("log")));
        let child = cmd.spawn().expect("spawn ptbc host");
        net::wait_for("ptbc host to listen", Duration::from_secs(20), || {
            std::fs::read_to_string(&log).is_ok_and(|s| s.contains("listening on"))
        });
        child
    }

    /// Adds host C with a veth to A and its daemon. `switched`: A's two links are joined by a
    /// bridge in A (one subnet, so B and C reach each other through it, as on one switch);
    /// otherwise C is on a subnet of its own that B cannot reach.
    fn add_c(&mut self, switched: bool) {
        let tag = self.a.trim_start_matches("ptbcA").to_string();
        let (c, va, vc) = (
            format!("ptbcC{tag}"),
            format!("pvc{tag}"),
            format!("pvcc{tag}"),
        );
        let subnet = self.ip_a.rsplit_once('.').map(|(net, _)| net.to_string());
        let subnet = subnet.expect("dotted address");
        sh_ok(&format!(
            "ip netns add {c} && ip link add {va} netns {a} type veth peer name {vc} netns {c} && \
             ip -n {c} link set {vc} up && ip -n {c} link set lo up && ip -n {a} link set {va} up",
            a = self.a
        ));
        let ip_c = if switched {
            sh_ok(&format!(
                "ip -n {a} link add br{tag} type bridge && ip -n {a} addr del {ipa}/24 dev {vab} && \
                 ip -n {a} link set {vab} master br{tag} && ip -n {a} link set {va} master br{tag} && \
                 ip -n {a} addr add {ipa}/24 dev br{tag} && ip -n {a} link set br{tag} up",
                a = self.a,
                ipa = self.ip_a,
                vab = self.veth_a
            ));
            format!("{subnet}.3")
        } else {
            let other = subnet.replacen("10.213.", "10.214.", 1);
            sh_ok(&format!("ip -n {} addr add {other}.1/24 dev {va}", self.a));
            format!("{other}.3")
        };
        sh_ok(&format!("ip -n {c} addr add {ip_c}/24 dev {vc}"));
        let daemon = self.spawn_daemon(&c, "C", &ip_c, SECRET);
        self.c = Some(Third {
            ns: c,
            ip: ip_c,
            daemon: Some(daemon),
        });
    }

    /// The hosts file of A, B and C.
    fn hosts_file3(&self, agents: [&str; 3]) -> PathBuf {
        let c = self.c.as_ref().expect("host C");
        let path = self.dir.join("hosts3.toml");
        std::fs::write(
            &path,
            format!(
                "[[host]]\nname = \"A\"\nlauncher = true\nagents = [{}]\n\n\
                 [[host]]\nname = \"B\"\nendpoints = [\"tcp/{}:7447\"]\nagents = [{}]\n\n\
                 [[host]]\nname = \"C\"\nendpoints = [\"tcp/{}:7447\"]\nagents = [{}]\n",
                agents[0], self.ip_b, agents[1], c.ip, agents[2]
            ),
        )
        .expect("hosts file");
        path
    }

    fn daemon_log(&self) -> String {
        std::fs::read_to_string(self.dir.join("daemon.log")).unwrap_or_default()
    }

    /// `ptbc run --hosts` on A.
    fn run(&self, scenario: Option<&Path>, hosts: &Path, out: &Path, secret: &str) -> Command {
        let (hosts, out) = (hosts.to_string_lossy(), out.to_string_lossy());
        let mut args = vec!["run", "--hosts", &hosts, "--out", &out, "--quiet"];
        let s;
        if let Some(p) = scenario {
            s = p.to_string_lossy().into_owned();
            args.insert(1, &s);
        }
        let mut c = self.command(&self.a, &bin("ptbc"), &args);
        c.env("PTBC_HOST_SECRET", secret);
        c
    }

    fn pids(&self, ns: &str) -> Vec<u32> {
        self_pids(ns)
    }

    /// Only the daemon (if running) is left: no process in A, nothing but the daemon in B, and
    /// no file of any run in the daemon's /dev/shm and /tmp (`-xdev`: the tmpfs mounts
    /// themselves, not the target directory bound into them).
    fn assert_nothing_left(&mut self) {
        let daemon = self.daemon.as_mut().and_then(|d| match d.try_wait() {
            Ok(None) => Some(d.id()),
            _ => None,
        });
        let relay = self.relay.as_ref().map(Child::id);
        net::wait_for(
            "host A to be empty (but for the relay)",
            Duration::from_secs(10),
            || self.pids(&self.a).iter().all(|&p| Some(p) == relay),
        );
        net::wait_for(
            "host B to hold only its daemon",
            Duration::from_secs(10),
            || self.pids(&self.b).iter().all(|&p| Some(p) == daemon),
        );
        if let Some(pid) = daemon {
            assert_no_run_files(pid, "B");
        }
        if let Some(c) = self.c.as_mut() {
            let daemon = c.daemon.as_mut().and_then(|d| match d.try_wait() {
                Ok(None) => Some(d.id()),
                _ => None,
            });
            let ns = c.ns.clone();
            net::wait_for(
                "host C to hold only its daemon",
                Duration::from_secs(10),
                || self_pids(&ns).iter().all(|&p| Some(p) == daemon),
            );
            if let Some(pid) = daemon {
                assert_no_run_files(pid, "C");
            }
        }
    }

    fn kill_daemon(&mut self) {
        if let Some(mut d) = self.daemon.take() {
            let _ = d.kill();
            let _ = d.wait();
        }
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        self.kill_daemon();
        self.stop_relay();
        if let Some(d) = self.c.as_mut().and_then(|c| c.daemon.as_mut()) {
            let _ = d.kill();
            let _ = d.wait();
        }
        let c = self.c.as_ref().map(|c| c.ns.clone());
        for ns in [Some(&self.a), Some(&self.b), c.as_ref()]
            .into_iter()
            .flatten()
        {
            for pid in self.pids(ns) {
                let _ = sh(&format!("kill -9 {pid}"));
            }
            let _ = sh(&format!("ip netns del {ns}"));
        }
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        } else {
            eprintln!("kept for diagnosis: {}", self.dir.display());
        }
    }
}

fn simulate(scenario: Option<&Path>, out: &Path) {
    let out_s = out.to_string_lossy().into_owned();
    let mut args = vec!["simulate", "--out", &out_s, "--quiet"];
    let s;
    if let Some(p) = scenario {
        s = p.to_string_lossy().into_owned();
        args.insert(1, &s);
    }
    ptbc_ok(&args, TIMEOUT);
}

fn output_text(out: &Output) -> String {
    format!(
        "status {:?}\nstdout: {}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// Runs the split and checks it equals `ptbc simulate`; returns the run's exchange rounds per second of
/// its run phase (summary.json, as `ptbc bench` counts them).
fn split_equals_simulate(h: &mut Hosts, name: &str, scenario: Option<&Path>, hosts: &Path) -> f64 {
    let (net_dir, sim_dir) = (
        h.dir.join(format!("{name}-run")),
        h.dir.join(format!("{name}-sim")),
    );
    let start = Instant::now();
    let out = run_with_deadline(&mut h.run(scenario, hosts, &net_dir, SECRET), TIMEOUT);
    let wall = start.elapsed().as_secs_f64();
    assert!(
        out.status.success(),
        "{name}: ptbc run --hosts failed: {}\ndaemon: {}",
        output_text(&out),
        h.daemon_log()
    );
    simulate(scenario, &sim_dir);
    for f in ["metrics.csv", "trajectory.csv"] {
        assert_same_file(&net_dir, &sim_dir, f);
    }
    let s = summary(&net_dir);
    assert_eq!(s["status"], "completed", "{s}");
    h.assert_nothing_left();
    let e = &s["execution"];
    let rounds = e["exchange_rounds"].as_f64().unwrap_or(f64::NAN);
    let rate = rounds / e["run_phase_s"].as_f64().unwrap_or(f64::NAN);
    eprintln!(
        "{name}: {rounds} exchange rounds over two hosts at {rate:.0} rounds/s ({wall:.2} s wall, start-up included)"
    );
    rate
}

#[test]
fn split_over_two_hosts_equals_simulate_and_a_wrong_secret_is_refused() {
    skip_unless_supported!();
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut h = Hosts::new();
    h.start_daemon(SECRET);
    let hosts = h.hosts_file("\"1-5\"", "\"6-10\"");

    // A launcher without the secret is refused; the daemon keeps serving.
    let bad = h.dir.join("bad");
    let out = run_with_deadline(&mut h.run(None, &hosts, &bad, "not-the-secret"), TIMEOUT);
    assert!(
        !out.status.success(),
        "a wrong secret was accepted: {}",
        output_text(&out)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("host B") && err.contains("secret"), "{err}");
    assert!(
        h.daemon_log()
            .contains("refused a run request: wrong or missing shared secret")
    );
    h.assert_nothing_left();

    // The paper example, agents 1-5 on A and 6-10 on B.
    split_equals_simulate(&mut h, "paper", None, &hosts);

    // With 1 ms more delay each way: the same files. Not `tc qdisc … netem delay 1ms`: this
    // kernel (a Firecracker VM) has no sch_netem and no other qdisc that delays every packet,
    // so a relay in A (ptbc-delay-relay) forwards each chunk 1 ms after it read it, both ways.
    let via = h.start_relay(1.0);
    let delayed = h.hosts_file_via("\"1-5\"", "\"6-10\"", &via);
    let rate = split_equals_simulate(&mut h, "paper-delay-1ms", None, &delayed);
    assert!(rate.is_finite() && rate > 0.0, "rounds/s: {rate}");
    h.stop_relay();

    // N = 50, agents 1-25 on A and 26-50 on B.
    let scenario = h.dir.join("n50.toml");
    // To t = 1 (the grid is densest near T = 3): 16 k lock-step rounds of 50 agents take
    // minutes on a loaded 2-core machine.
    let n50 = random_balanced_scenario(50, 14, 1.0)
        .replace("checkpoints = [1.0, 2.0, 2.9]", "checkpoints = [1.0]");
    std::fs::write(&scenario, n50).expect("scenario");
    let hosts50 = h.hosts_file("\"1-25\"", "\"26-50\"");
    split_equals_simulate(&mut h, "n50", Some(&scenario), &hosts50);
}

/// Starts the paper example split over A and B, waits until it is going, does `fault`, and
/// checks the run fails within 10 s naming host B with nothing left.
fn fault_fails_the_run_naming_host_b(fault: impl FnOnce(&mut Hosts)) -> Hosts {
    let mut h = Hosts::new();
    h.start_daemon(SECRET);
    let hosts = h.hosts_file("\"1-5\"", "\"6-10\"");
    let out_dir = h.dir.join("fault");
    let mut run = h.run(None, &hosts, &out_dir, SECRET);
    // Slow enough to be mid-run when the fault comes.
    run.args(["--pace", "1"]);
    run.stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = run.spawn().expect("spawn ptbc run");
    let log = h.dir.join("daemon.log");
    net::wait_for("the run to go on host B", Duration::from_secs(60), || {
        std::fs::read_to_string(&log).is_ok_and(|s| s.contains("agents started"))
    });
    std::thread::sleep(Duration::from_millis(1500));
    let at = Instant::now();
    fault(&mut h);
    let out = loop {
        if child.try_wait().expect("try_wait").is_some() {
            break child.wait_with_output().expect("output");
        }
        if at.elapsed() > Duration::from_secs(20) {
            let _ = child.kill();
            panic!(
                "ptbc run did not end within 20 s of the fault: {}",
                output_text(&child.wait_with_output().expect("output"))
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let took = at.elapsed();
    assert!(
        !out.status.success(),
        "the run did not fail: {}",
        output_text(&out)
    );
    assert!(
        took < Duration::from_secs(10),
        "the run took {took:?} to fail: {}",
        output_text(&out)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("host B"),
        "the failure does not name host B: {err}"
    );
    let s = summary(&out_dir);
    assert_eq!(s["status"], "failed", "{s}");
    assert!(
        metrics(&out_dir).len() > 10,
        "the rows before the fault were not flushed"
    );
    h
}

#[test]
fn a_killed_host_daemon_fails_the_run_naming_the_host() {
    skip_unless_supported!();
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut h = fault_fails_the_run_naming_host_b(|h| h.kill_daemon());
    h.assert_nothing_left();
    // A new daemon serves the next run.
    h.start_daemon(SECRET);
    let hosts = h.hosts_file("\"1-5\"", "\"6-10\"");
    split_equals_simulate(&mut h, "after-kill", None, &hosts);
}

#[test]
fn a_link_taken_down_fails_the_run_naming_the_host() {
    skip_unless_supported!();
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut h = fault_fails_the_run_naming_host_b(|h| {
        sh_ok(&format!("ip -n {} link set {} down", h.a, h.veth_a));
    });
    // The daemon notices the silent launcher, ends its agents and survives.
    let log = h.dir.join("daemon.log");
    net::wait_for("host B to give the run up", Duration::from_secs(15), || {
        std::fs::read_to_string(&log).is_ok_and(|s| s.contains("failed here"))
    });
    h.assert_nothing_left();
    sh_ok(&format!("ip -n {} link set {} up", h.a, h.veth_a));
    let hosts = h.hosts_file("\"1-5\"", "\"6-10\"");
    split_equals_simulate(&mut h, "after-link-down", None, &hosts);
}

/// Three hosts on one switch (a bridge in A): B and C also exchange estimates with each other,
/// over their own connection (Zenoh peer to peer, found by gossip through A). Every host holds
/// its agents' readiness until it sees the others' subscriptions, so nothing published from
/// step 0 on is missed; the files equal `ptbc simulate`.
#[test]
fn split_over_three_hosts_equals_simulate() {
    skip_unless_supported!();
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut h = Hosts::new();
    h.start_daemon(SECRET);
    h.add_c(true);
    let hosts = h.hosts_file3(["\"1-4\"", "\"5-7\"", "\"8-10\""]);
    split_equals_simulate(&mut h, "paper-3-hosts", None, &hosts);
}

/// Three hosts where B and C cannot reach each other (C on a subnet of its own behind A): the
/// run fails at start-up with a reason that says the hosts must reach each other, and nothing
/// is left on any host.
#[test]
fn three_hosts_that_cannot_reach_each_other_fail_at_start_up_saying_so() {
    skip_unless_supported!();
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut h = Hosts::new();
    h.start_daemon(SECRET);
    h.add_c(false);
    let hosts = h.hosts_file3(["\"1-4\"", "\"5-7\"", "\"8-10\""]);
    let out_dir = h.dir.join("unreachable");
    let out = run_with_deadline(&mut h.run(None, &hosts, &out_dir, SECRET), TIMEOUT);
    assert!(!out.status.success(), "{}", output_text(&out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("must reach every other directly"),
        "{}",
        output_text(&out)
    );
    assert_eq!(summary(&out_dir)["status"], "failed");
    h.assert_nothing_left();
}
