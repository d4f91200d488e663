//! The iceoryx2 root of this user: the folder that holds the service, node and event files of
//! every run this user starts (`global.root_path` of each run's [`Config`](iceoryx2::prelude::Config)).
//! Its shared-memory segments live in `/dev/shm`, named by the run's prefix.
//!
//! iceoryx2's default root, `/tmp/iceoryx2/`, is one folder for everybody: the first user
//! creates it (mode 0750) and every other user's node creation fails there. ptbc gives each user
//! their own:
//!
//! 1. `$XDG_RUNTIME_DIR/iceoryx2/` when `XDG_RUNTIME_DIR` names a private folder of this user
//!    (a directory, not a symlink, owned by the user, no access for group or others — what
//!    systemd-logind makes at `/run/user/<uid>`) short enough for the event sockets' paths;
//! 2. otherwise `/dev/shm/iceoryx2-<uid>/` when `/dev/shm` is a tmpfs (where iceoryx2 keeps
//!    the run's segments anyway);
//! 3. otherwise `/tmp/iceoryx2-<uid>/`.
//!
//! Not `/tmp` first: every node and service of a run creates files there, and iceoryx2 syncs
//! each one to disk (`fsync`) as it writes it. On a disk file system (ext4 `/tmp`) that was
//! most of a 256-agent start-up (inode allocation and journal-less syncs: 3.8–4.3 s against
//! 1.1–1.4 s on tmpfs, same binaries); on tmpfs the sync is free.
//!
//! The folder is made with mode 0700 if it is missing. One that exists must be a directory of
//! this user that nobody else can write; one another user made (to squat the name, or by
//! accident) is refused with [`RootError`], which says what to do, and nothing of the run is
//! put there. The choice depends on the environment only through `XDG_RUNTIME_DIR`: every
//! process of a run inherits it from `ptbc run`, and `run.json` records the root for readers
//! outside the run.

use std::fs;
use std::io;
use std::os::unix::fs::{DirBuilderExt, MetadataExt};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Longest event-socket file name iceoryx2 0.10 makes in the root: `ptbc_<16 hex>_` (22), a
/// `u128` in decimal (up to 39 digits) and `.event`.
const LONGEST_SOCKET_NAME: usize = 22 + 39 + 6;
/// `sun_path` of a Unix socket holds 107 bytes and a NUL.
const SOCKET_PATH_MAX: usize = 107;

/// Why this user's iceoryx2 root cannot be used.
#[derive(Debug, Clone, thiserror::Error)]
pub enum RootError {
    #[error(
        "the iceoryx2 folder {path} belongs to uid {owner}, not to you (uid {uid}), so ptbc \
         will not put its files there; have it removed (`rm -r {path}` by its owner or root) or \
         set XDG_RUNTIME_DIR to a folder only you can write (`mkdir -m 700 ~/.ptbc-run && \
         XDG_RUNTIME_DIR=~/.ptbc-run ptbc run`)"
    )]
    NotOurs { path: String, owner: u32, uid: u32 },
    #[error(
        "the iceoryx2 folder {path} can be written by other users (mode {mode:03o}); make it \
         private with `chmod 700 {path}`"
    )]
    OpenToOthers { path: String, mode: u32 },
    #[error(
        "the iceoryx2 folder {path} is not a directory (a symlink or a file); remove it, or set \
         XDG_RUNTIME_DIR to a folder only you can write"
    )]
    NotADirectory { path: String },
    #[error(
        "cannot create the iceoryx2 folder {path}: {reason}; make {parent} writable for you, \
         or set XDG_RUNTIME_DIR to a folder only you can write"
    )]
    Create {
        path: String,
        parent: String,
        reason: String,
    },
}

/// This user's iceoryx2 root, with a trailing `/` (as iceoryx2's own default has), made and
/// checked once per process.
pub fn iceoryx2_root() -> Result<&'static Path, RootError> {
    static ROOT: OnceLock<Result<PathBuf, RootError>> = OnceLock::new();
    ROOT.get_or_init(|| {
        let uid = rustix::process::geteuid().as_raw();
        let root = choose_root(std::env::var_os("XDG_RUNTIME_DIR").as_deref(), uid);
        prepare_root(&root, uid).map(|()| root)
    })
    .as_ref()
    .map(PathBuf::as_path)
    .map_err(Clone::clone)
}

/// The root for user `uid` given `XDG_RUNTIME_DIR` (see the module documentation).
pub(crate) fn choose_root(xdg_runtime_dir: Option<&std::ffi::OsStr>, uid: u32) -> PathBuf {
    let private = xdg_runtime_dir.map(Path::new).filter(|dir| {
        dir.is_absolute()
            && fs::symlink_metadata(dir)
                .is_ok_and(|m| m.file_type().is_dir() && m.uid() == uid && m.mode() & 0o077 == 0)
    });
    match private {
        Some(dir)
            if dir.join("iceoryx2/").as_os_str().len() + LONGEST_SOCKET_NAME <= SOCKET_PATH_MAX =>
        {
            dir.join("iceoryx2/")
        }
        _ if shm_is_tmpfs() => PathBuf::from(format!("{SHM}/iceoryx2-{uid}/")),
        _ => PathBuf::from(format!("/tmp/iceoryx2-{uid}/")),
    }
}

/// Where iceoryx2 0.10 puts its shared-memory segments on Linux.
const SHM: &str = "/dev/shm";

/// `f_type` of a tmpfs (`TMPFS_MAGIC` of linux/magic.h).
const TMPFS_MAGIC: u64 = 0x0102_1994;

/// Whether `/dev/shm` is a memory file system: a folder there costs no disk syncs.
fn shm_is_tmpfs() -> bool {
    // `f_type` is signed on x86-64; the magic is positive either way.
    rustix::fs::statfs(SHM).is_ok_and(|s| s.f_type as u64 == TMPFS_MAGIC)
}

/// Makes `root` (mode 0700) or checks that the folder there is a private one of `uid`.
pub(crate) fn prepare_root(root: &Path, uid: u32) -> Result<(), RootError> {
    // Without the trailing `/`, which would make `lstat` follow a symlink.
    let root: PathBuf = root.components().collect();
    let root = root.as_path();
    let shown = || root.display().to_string();
    let cannot_create = |e: io::Error| RootError::Create {
        path: shown(),
        parent: root
            .parent()
            .map_or_else(|| "/".into(), |p| p.display().to_string()),
        reason: e.to_string(),
    };
    match fs::DirBuilder::new().mode(0o700).create(root) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(cannot_create(e)),
    }
    let meta = fs::symlink_metadata(root).map_err(cannot_create)?;
    if !meta.file_type().is_dir() {
        return Err(RootError::NotADirectory { path: shown() });
    }
    if meta.uid() != uid {
        return Err(RootError::NotOurs {
            path: shown(),
            owner: meta.uid(),
            uid,
        });
    }
    if meta.mode() & 0o022 != 0 {
        return Err(RootError::OpenToOthers {
            path: shown(),
            mode: meta.mode() & 0o7777,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("ptbc-root-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn root_is_private_per_user_and_xdg_only_when_private() {
        let uid = rustix::process::geteuid().as_raw();
        let fallback = |uid: u32| {
            let dir = if shm_is_tmpfs() { SHM } else { "/tmp" };
            PathBuf::from(format!("{dir}/iceoryx2-{uid}/"))
        };
        assert_eq!(choose_root(None, uid), fallback(uid));
        let xdg = scratch("xdg");
        fs::set_permissions(&xdg, fs::Permissions::from_mode(0o700)).unwrap();
        assert_eq!(
            choose_root(Some(xdg.as_os_str()), uid),
            xdg.join("iceoryx2/")
        );
        // Open to others, someone else's, relative or too long: not used.
        fs::set_permissions(&xdg, fs::Permissions::from_mode(0o755)).unwrap();
        assert_eq!(choose_root(Some(xdg.as_os_str()), uid), fallback(uid));
        fs::set_permissions(&xdg, fs::Permissions::from_mode(0o700)).unwrap();
        assert_eq!(
            choose_root(Some(xdg.as_os_str()), uid + 1),
            fallback(uid + 1)
        );
        assert_eq!(choose_root(Some("run/user".as_ref()), uid), fallback(uid));
        let long = xdg.join("x".repeat(60));
        fs::create_dir(&long).unwrap();
        fs::set_permissions(&long, fs::Permissions::from_mode(0o700)).unwrap();
        assert_eq!(choose_root(Some(long.as_os_str()), uid), fallback(uid));
        fs::remove_dir_all(&xdg).unwrap();
    }

    #[test]
    fn a_root_that_is_not_a_private_folder_of_ours_is_refused() {
        let uid = rustix::process::geteuid().as_raw();
        let dir = scratch("prepare");
        let root = dir.join("iceoryx2");
        prepare_root(&root, uid).unwrap();
        let mode = fs::metadata(&root).unwrap().mode() & 0o777;
        assert_eq!(mode & 0o077, 0, "made with mode {mode:o}");
        prepare_root(&root, uid).unwrap();
        let e = prepare_root(&root, uid + 1).unwrap_err().to_string();
        assert!(
            e.contains("belongs to uid") && e.contains("XDG_RUNTIME_DIR"),
            "{e}"
        );
        fs::set_permissions(&root, fs::Permissions::from_mode(0o777)).unwrap();
        let e = prepare_root(&root, uid).unwrap_err().to_string();
        assert!(e.contains("chmod 700") && e.contains("777"), "{e}");
        let link = dir.join("link");
        std::os::unix::fs::symlink(&root, &link).unwrap();
        let e = prepare_root(&link, uid).unwrap_err().to_string();
        assert!(e.contains("not a directory"), "{e}");
        fs::remove_dir_all(&dir).unwrap();
    }
}
