//! The client pty's slave: who may open it (mode, `--link-group`) and an inotify watch of who
//! opens and closes it.

use std::os::fd::{AsFd, BorrowedFd};
use std::os::unix::fs::PermissionsExt;
use std::path::Path;

use anyhow::Context;
use nix::sys::inotify::{AddWatchFlags, InitFlags, Inotify};

/// A group name or number (`--link-group`).
pub fn group_id(group: &str) -> anyhow::Result<u32> {
    if let Ok(gid) = group.parse::<u32>() {
        return Ok(gid);
    }
    let found = nix::unistd::Group::from_name(group)
        .with_context(|| format!("looking up the group {group}"))?;
    found
        .map(|g| g.gid.as_raw())
        .with_context(|| format!("no group named {group} (--link-group)"))
}

/// Mode 0600 on the pty slave, or 0660 with the group.
pub fn set_slave_access(slave: &Path, group: Option<u32>) -> anyhow::Result<()> {
    let mode = match group {
        Some(gid) => {
            std::os::unix::fs::chown(slave, None, Some(gid))
                .with_context(|| format!("cannot give {} to group {gid}", slave.display()))?;
            0o660
        }
        None => 0o600,
    };
    std::fs::set_permissions(slave, std::fs::Permissions::from_mode(mode))
        .with_context(|| format!("cannot set the mode of {}", slave.display()))
}

/// An inotify watch of the pty slave: its opens and closes by clients.
pub struct SlaveWatch {
    inotify: Inotify,
}

impl SlaveWatch {
    /// Watches `slave`; `None` if inotify is not available.
    pub fn new(slave: &Path) -> Option<SlaveWatch> {
        let inotify = Inotify::init(InitFlags::IN_NONBLOCK | InitFlags::IN_CLOEXEC).ok()?;
        let mask = AddWatchFlags::IN_OPEN
            | AddWatchFlags::IN_CLOSE_WRITE
            | AddWatchFlags::IN_CLOSE_NOWRITE;
        inotify.add_watch(slave, mask).ok()?;
        Some(SlaveWatch { inotify })
    }

    /// The fd to poll.
    pub fn fd(&self) -> BorrowedFd<'_> {
        self.inotify.as_fd()
    }

    /// Calls `f(true)` per open and `f(false)` per close since the last call, in order.
    pub fn read_events(&self, mut f: impl FnMut(bool)) {
        let closed = AddWatchFlags::IN_CLOSE_WRITE | AddWatchFlags::IN_CLOSE_NOWRITE;
        // Non-blocking: an error (EAGAIN) means nothing more to read.
        while let Ok(events) = self.inotify.read_events() {
            if events.is_empty() {
                break;
            }
            for e in events {
                if e.mask.contains(AddWatchFlags::IN_OPEN) {
                    f(true);
                }
                if e.mask.intersects(closed) {
                    f(false);
                }
            }
        }
    }
}
