//! The Python environment of the tests that run Python: a virtual environment under
//! `target/py-venv`, made with `python3 -m venv` from the pinned `tools/requirements.txt` on
//! first use and reused after that.
//!
//! Several test threads and test processes may ask at once: one of them builds the environment
//! while holding an exclusive lock on `target/py-venv.lock`, the others wait for the lock and
//! then find it ready. `target/py-venv/ptbc-requirements.txt` is a copy of the requirements the
//! environment was built from, written last; an environment without it (a build that was
//! interrupted) or with other contents (the file changed) is built again from scratch.
//! `PTBC_PYTHON` names the interpreter that creates the environment (default `python3`).

use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

const REQUIREMENTS: &str = "tools/requirements.txt";
const MARKER: &str = "ptbc-requirements.txt";

/// The Python interpreter of the tests' environment, with every package of
/// `tools/requirements.txt` installed. Fails the test with one line saying why and what to do
/// when the environment cannot be made.
pub fn interpreter() -> PathBuf {
    static READY: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    match READY.get_or_init(prepare) {
        Ok(python) => python.clone(),
        Err(why) => panic!("{why}"),
    }
}

fn base_python() -> String {
    std::env::var("PTBC_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ lies inside the workspace")
        .to_owned()
}

/// `target/` of the test executable (`target/<profile>/deps/<test>`).
fn target_dir() -> Result<PathBuf, String> {
    let exe = std::env::current_exe().map_err(|e| format!("locating the test executable: {e}"))?;
    exe.ancestors()
        .nth(3)
        .map(Path::to_owned)
        .ok_or_else(|| format!("{}: not inside target/<profile>/deps", exe.display()))
}

fn prepare() -> Result<PathBuf, String> {
    let req_path = repo_root().join(REQUIREMENTS);
    let requirements =
        fs::read(&req_path).map_err(|e| format!("reading {}: {e}", req_path.display()))?;
    let target = target_dir()?;
    let venv = target.join("py-venv");
    let python = venv.join("bin").join("python");
    fs::create_dir_all(&target).map_err(|e| format!("creating {}: {e}", target.display()))?;
    let lock_path = target.join("py-venv.lock");
    let lock =
        File::create(&lock_path).map_err(|e| format!("creating {}: {e}", lock_path.display()))?;
    lock.lock()
        .map_err(|e| format!("locking {}: {e}", lock_path.display()))?;
    // What the environment is made of: the requirements and the interpreter that made it.
    let mut wanted = requirements;
    wanted.extend_from_slice(format!("# made by: {}\n", base_python()).as_bytes());
    if fs::read(venv.join(MARKER)).is_ok_and(|m| m == wanted) && python.is_file() {
        return Ok(python);
    }
    // `lock` is held until this function returns.
    build(&venv, &python, &req_path, &wanted)?;
    Ok(python)
}

fn build(venv: &Path, python: &Path, req_path: &Path, marker_text: &[u8]) -> Result<(), String> {
    let started = std::time::Instant::now();
    eprintln!(
        "creating the tests' Python environment {} from {REQUIREMENTS} (once)",
        venv.display()
    );
    match fs::remove_dir_all(venv) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(format!("removing the old {}: {e}", venv.display())),
    }
    let base = base_python();
    let venv_s = venv.to_string_lossy();
    run(&base, &["-m", "venv", &venv_s]).map_err(|e| match e {
        Failure::Start(e) => format!(
            "the Python tests need Python 3 and cannot start `{base}` ({e}): install Python 3 \
             with its venv module (Debian: apt-get install python3 python3-venv) or set \
             PTBC_PYTHON to an interpreter"
        ),
        Failure::Exit(why) => format!(
            "`{base} -m venv {venv_s}` failed ({why}): install Python's venv module (Debian: \
             apt-get install python3-venv) or set PTBC_PYTHON to an interpreter that has it"
        ),
    })?;
    let python_s = python.to_string_lossy();
    let req_s = req_path.to_string_lossy();
    let pip = [
        "-m",
        "pip",
        "install",
        "--quiet",
        "--disable-pip-version-check",
        "--retries",
        "2",
        "-r",
        &req_s,
    ];
    run(&python_s, &pip).map_err(|e| {
        let why = match e {
            Failure::Start(e) => e.to_string(),
            Failure::Exit(why) => why,
        };
        format!(
            "installing {REQUIREMENTS} into {} failed ({why}): the first run of the Python \
             tests needs access to the Python package index (pip); re-run the tests once it \
             is reachable",
            venv.display()
        )
    })?;
    let marker = venv.join(MARKER);
    fs::write(&marker, marker_text).map_err(|e| format!("writing {}: {e}", marker.display()))?;
    eprintln!(
        "created {} in {:.1} s",
        venv.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

enum Failure {
    Start(std::io::Error),
    /// Exit status and the last line the command wrote to stderr.
    Exit(String),
}

fn run(program: &str, args: &[&str]) -> Result<(), Failure> {
    let out = Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .map_err(Failure::Start)?;
    if out.status.success() {
        return Ok(());
    }
    let stderr = String::from_utf8_lossy(&out.stderr);
    let last = stderr
        .lines()
        .map(str::trim)
        .rfind(|l| !l.is_empty())
        .unwrap_or("no message");
    Err(Failure::Exit(format!("{}: {last}", out.status)))
}
