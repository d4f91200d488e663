//! `ptbc-delay-relay LISTEN TARGET DELAY_MS`: a TCP relay that forwards every chunk it reads
//! `DELAY_MS` milliseconds after it read it, in both directions, in order. It adds the link delay
//! of `tests/tests/hosts.rs` and `tools/hosts_bench.sh` in user space, because the kernel they
//! run on here (a Firecracker VM) has no `sch_netem` (`tc qdisc add … netem delay 1ms` says
//! "Specified qdisc kind is unknown") and no other qdisc that delays every packet.
//!
//! The delay is per chunk (what one `read` returned), one way: a request and its answer cross
//! it twice, like a veth with `netem delay 1ms` on each end. A chunk waits only for its own
//! deadline and for the chunks before it, so a burst is not serialised into one delay each.
//! It serves connections until killed; it prints `relaying LISTEN -> TARGET` once it listens.

use anyhow::{Context, Result, bail};
use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ptbc-delay-relay: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

fn run() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [listen, target, delay] = args.as_slice() else {
        bail!("usage: ptbc-delay-relay LISTEN_ADDR TARGET_ADDR DELAY_MS");
    };
    let listen: SocketAddr = listen.parse().context("LISTEN_ADDR")?;
    let target: SocketAddr = target.parse().context("TARGET_ADDR")?;
    let delay_ms: f64 = delay.parse().context("DELAY_MS")?;
    let delay = Duration::try_from_secs_f64(delay_ms / 1e3).context("DELAY_MS")?;
    let listener = TcpListener::bind(listen).with_context(|| format!("binding {listen}"))?;
    println!("relaying {listen} -> {target} with {delay_ms} ms per chunk and direction");
    for client in listener.incoming() {
        let Ok(client) = client else { continue };
        match TcpStream::connect(target) {
            Ok(server) => {
                if let Err(e) = splice(client, server, delay) {
                    eprintln!("ptbc-delay-relay: connection: {e:#}");
                }
            }
            // The client sees the refusal as the target's.
            Err(e) => eprintln!("ptbc-delay-relay: connecting {target}: {e}"),
        }
    }
    Ok(())
}

/// Both directions of one connection, each a reader and a writer thread.
fn splice(client: TcpStream, server: TcpStream, delay: Duration) -> Result<()> {
    for s in [&client, &server] {
        // Zenoh sets TCP_NODELAY on its own sockets; Nagle here would add delay of its own.
        s.set_nodelay(true).context("TCP_NODELAY")?;
    }
    for (from, to) in [(client.try_clone()?, server.try_clone()?), (server, client)] {
        let (tx, rx) = channel::<(Instant, Vec<u8>)>();
        let mut reader = from.try_clone()?;
        std::thread::spawn(move || {
            let mut buf = vec![0u8; 64 * 1024];
            while let Ok(n) = reader.read(&mut buf) {
                if n == 0
                    || tx
                        .send((Instant::now() + delay, buf[..n].to_vec()))
                        .is_err()
                {
                    break;
                }
            }
        });
        std::thread::spawn(move || forward(rx, from, to));
    }
    Ok(())
}

/// Writes each chunk at its deadline; at the end of the stream (or a failed write) shuts both
/// sockets, so that the other direction ends too.
fn forward(rx: Receiver<(Instant, Vec<u8>)>, from: TcpStream, mut to: TcpStream) {
    for (due, chunk) in rx {
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        if to.write_all(&chunk).is_err() {
            break;
        }
    }
    let _ = to.shutdown(Shutdown::Write);
    let _ = from.shutdown(Shutdown::Read);
}
