//! Helpers shared by the process-boundary tests: the built binary, children with a deadline,
//! waiting for `ready` lines, the Python interpreter of the real-client tests, and a pty link as
//! the transport of emcal-ndi's typed client.

#![allow(dead_code)] // each test file uses its own subset

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, ExitStatus, Output, Stdio};
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

/// The `emcal` binary cargo built for these tests.
pub fn emcal_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_emcal"))
}

/// A `Command` for the `emcal` binary with `args`.
pub fn emcal(args: &[&str]) -> Command {
    let mut cmd = Command::new(emcal_bin());
    cmd.args(args);
    cmd
}

/// The Python interpreter with the real NDI clients (ndicapi, scikit-surgerynditracker).
///
/// Taken from `EMCAL_PYTHON` (set by `.ci/test`), or the repository's `.venv` if it has been made.
/// Panics (the test fails, it is never skipped) with the command that fixes it when neither works.
pub fn python() -> PathBuf {
    let fix = "run `bash .ci/python-env` (it creates .venv with ndicapi and scikit-surgerynditracker \
               and prints its interpreter), then `export EMCAL_PYTHON=$(bash .ci/python-env)`; \
               or run the whole suite with `bash .ci/test`";
    let candidate = match std::env::var_os("EMCAL_PYTHON") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => {
            let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
            if !venv.exists() {
                panic!(
                    "EMCAL_PYTHON is not set and {} does not exist: {fix}",
                    venv.display()
                );
            }
            venv
        }
    };
    let check = Command::new(&candidate)
        .args(["-c", "import ndicapy, sksurgerynditracker"])
        .output();
    match check {
        Ok(out) if out.status.success() => candidate,
        Ok(out) => panic!(
            "{} cannot import ndicapy / sksurgerynditracker ({}): {fix}",
            candidate.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        ),
        Err(e) => panic!("cannot run {}: {e}: {fix}", candidate.display()),
    }
}

/// A client script in `tests/python/`.
pub fn python_script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/python")
        .join(name)
}

/// Runs the other lab (`tests/python/other_lab.py`, written apart from emcal-sim) with `args`
/// and parses what it prints (`simulate`: its truth.json; `score`: the score). Fails the test, with
/// the script's stderr, when it fails.
pub fn other_lab_json(args: &[&str]) -> serde_json::Value {
    let out = Command::new(python())
        .arg(python_script("other_lab.py"))
        .args(args)
        .output()
        .expect("run other_lab.py");
    assert!(
        out.status.success(),
        "other_lab.py {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("other_lab.py {args:?}: {e}: {stdout}"))
}

/// Runs `cmd` to completion with a deadline; kills it (and fails the test) if it overruns.
pub fn run_with_timeout(cmd: Command, timeout: Duration) -> Output {
    let (mut child, what) = spawn_piped(cmd);
    let out_pipe = child.stdout.take().map(drain);
    let err_pipe = child.stderr.take().map(drain);
    let status = wait_deadline(&mut child, timeout);
    let stdout = out_pipe
        .map(|h| h.join().unwrap_or_default())
        .unwrap_or_default();
    let stderr = err_pipe
        .map(|h| h.join().unwrap_or_default())
        .unwrap_or_default();
    match status {
        Some(status) => Output {
            status,
            stdout,
            stderr,
        },
        None => panic!(
            "{what} did not finish within {timeout:?}\nstdout:\n{}\nstderr:\n{}",
            String::from_utf8_lossy(&stdout),
            String::from_utf8_lossy(&stderr)
        ),
    }
}

/// Spawns `cmd` with no stdin and piped stdout/stderr; also returns its description.
fn spawn_piped(mut cmd: Command) -> (Child, String) {
    let what = format!("{cmd:?}");
    cmd.stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let child = cmd
        .spawn()
        .unwrap_or_else(|e| panic!("cannot spawn {what}: {e}"));
    (child, what)
}

fn drain<R: Read + Send + 'static>(mut r: R) -> thread::JoinHandle<Vec<u8>> {
    thread::spawn(move || {
        let mut buf = Vec::new();
        let _ = r.read_to_end(&mut buf);
        buf
    })
}

/// Waits for `child` until `timeout`; kills it and returns `None` if it is still running.
pub fn wait_deadline(child: &mut Child, timeout: Duration) -> Option<ExitStatus> {
    let deadline = Instant::now() + timeout;
    loop {
        match child.try_wait() {
            Ok(Some(status)) => return Some(status),
            Ok(None) if Instant::now() < deadline => thread::sleep(Duration::from_millis(10)),
            _ => {
                let _ = child.kill();
                let _ = child.wait();
                return None;
            }
        }
    }
}

/// A running `emcal` child (e.g. `emcal sim`) whose stdout is read line by line. Killed on drop.
#[derive(Debug)]
pub struct Running {
    /// The child.
    pub child: Child,
    lines: mpsc::Receiver<String>,
    stderr: Option<thread::JoinHandle<Vec<u8>>>,
    /// Every stdout line seen so far.
    pub seen: Vec<String>,
}

impl Running {
    /// Spawns `cmd` with piped stdout/stderr.
    pub fn spawn(cmd: Command) -> Running {
        let (mut child, _) = spawn_piped(cmd);
        let stdout: ChildStdout = child.stdout.take().expect("piped stdout");
        let (tx, lines) = mpsc::channel();
        thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let stderr = child.stderr.take().map(drain);
        Running {
            child,
            lines,
            stderr,
            seen: Vec::new(),
        }
    }

    /// Waits until a stdout line equal to `line` arrives (panics with what was seen after
    /// `timeout`, or if the child exits first).
    pub fn wait_line(&mut self, line: &str, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        loop {
            if self.seen.iter().any(|l| l == line) {
                return;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left.min(Duration::from_millis(50))) {
                Ok(l) => self.seen.push(l),
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    if let Ok(Some(status)) = self.child.try_wait() {
                        let stderr = self.take_stderr();
                        panic!(
                            "child exited ({status}) before printing {line:?}; stdout {:?}; stderr:\n{stderr}",
                            self.seen
                        );
                    }
                    if left.is_zero() {
                        panic!(
                            "no {line:?} within {timeout:?}; stdout so far {:?}",
                            self.seen
                        );
                    }
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    let status = wait_deadline(&mut self.child, Duration::from_secs(5));
                    let stderr = self.take_stderr();
                    panic!(
                        "stdout closed ({status:?}) before {line:?}; stdout {:?}; stderr:\n{stderr}",
                        self.seen
                    );
                }
            }
        }
    }

    /// Waits for the `ready <link>` line of a link.
    pub fn wait_ready(&mut self, link: &Path, timeout: Duration) {
        self.wait_line(&format!("ready {}", link.display()), timeout);
    }

    /// Sends SIGTERM and waits (at most `timeout`) for the exit; returns the status and stderr.
    pub fn terminate(self, timeout: Duration) -> (ExitStatus, String) {
        self.signal(nix::sys::signal::Signal::SIGTERM, timeout)
    }

    /// Sends `signal` and waits (at most `timeout`) for the exit; returns the status and stderr.
    pub fn signal(
        mut self,
        signal: nix::sys::signal::Signal,
        timeout: Duration,
    ) -> (ExitStatus, String) {
        let pid = nix::unistd::Pid::from_raw(self.child.id() as i32);
        let _ = nix::sys::signal::kill(pid, signal);
        let status = wait_deadline(&mut self.child, timeout)
            .unwrap_or_else(|| panic!("child did not exit within {timeout:?} of {signal}"));
        (status, self.take_stderr())
    }

    /// [`Running::terminate`], also returning every stdout line of the run (the proxy's summary
    /// is printed there at its exit).
    pub fn terminate_with_stdout(mut self, timeout: Duration) -> (ExitStatus, String, Vec<String>) {
        let pid = nix::unistd::Pid::from_raw(self.child.id() as i32);
        let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
        let status = wait_deadline(&mut self.child, timeout)
            .unwrap_or_else(|| panic!("child did not exit within {timeout:?} of SIGTERM"));
        let stderr = self.take_stderr();
        // The reader thread ends at the end of stdout, which closes the channel.
        while let Ok(line) = self.lines.recv_timeout(Duration::from_secs(5)) {
            self.seen.push(line);
        }
        (status, stderr, std::mem::take(&mut self.seen))
    }

    /// SIGTERM, then asserts a clean exit (status 0); returns stderr.
    pub fn stop_ok(self) -> String {
        let (status, stderr) = self.terminate(Duration::from_secs(10));
        assert!(
            status.success(),
            "exit {status} after SIGTERM; stderr:\n{stderr}"
        );
        stderr
    }

    fn take_stderr(&mut self) -> String {
        match self.stderr.take() {
            Some(h) => {
                if matches!(self.child.try_wait(), Ok(None)) {
                    return "(still running)".into();
                }
                String::from_utf8_lossy(&h.join().unwrap_or_default()).into_owned()
            }
            None => String::new(),
        }
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Starts `emcal [-v] sim --link DIR/aurora [--scenario DIR/scenario.toml] EXTRA...` and waits for
/// its `ready` line. `scenario`: TOML text written to the scenario file first.
pub fn start_sim(dir: &Path, scenario: Option<&str>, extra: &[&str]) -> (Running, PathBuf) {
    let link = dir.join("aurora");
    let mut cmd = Command::new(emcal_bin());
    cmd.args(["-v", "sim", "--link"]).arg(&link);
    if let Some(text) = scenario {
        let path = dir.join("scenario.toml");
        std::fs::write(&path, text).expect("write the scenario");
        cmd.arg("--scenario").arg(path);
    }
    cmd.args(extra);
    let mut sim = Running::spawn(cmd);
    sim.wait_ready(&link, Duration::from_secs(20));
    (sim, link)
}

/// A JSON array of unsigned integers.
pub fn u64s(v: &serde_json::Value) -> Vec<u64> {
    match v.as_array() {
        Some(a) => a
            .iter()
            .map(|x| x.as_u64().unwrap_or_else(|| panic!("not a u64: {x}")))
            .collect(),
        None => panic!("not an array: {v}"),
    }
}

/// Runs the Python client `script` with `args` against a running sim (at most 90 s), then stops
/// the sim (asserting a clean exit). Asserts the client succeeded; returns its JSON report and the
/// sim's stderr.
pub fn run_client(
    sim: Running,
    script: &str,
    args: &[&std::ffi::OsStr],
) -> (serde_json::Value, String) {
    let mut client = Command::new(python());
    client.arg(python_script(script)).args(args);
    let out = run_with_timeout(client, Duration::from_secs(90));
    let stderr = sim.stop_ok();
    assert!(
        out.status.success(),
        "{script} failed: {}\nsim stderr: {stderr}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{script} printed no JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    });
    (report, stderr)
}

/// A client's end of a pty link (raw, non-blocking) as the [`Transport`] of emcal-ndi's typed
/// client. A break shows on a pty as a full flush followed by silence.
///
/// [`Transport`]: emcal_ndi::client::Transport
#[derive(Debug)]
pub struct PtyTransport {
    port: std::fs::File,
}

impl PtyTransport {
    /// Opens `link` raw at 9600.
    pub fn open(link: &Path) -> PtyTransport {
        use nix::sys::termios::{self, SetArg};
        use std::os::unix::fs::OpenOptionsExt;
        let port = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(nix::libc::O_NOCTTY | nix::libc::O_NONBLOCK)
            .open(link)
            .unwrap_or_else(|e| panic!("open {}: {e}", link.display()));
        let mut tio = termios::tcgetattr(&port).expect("tcgetattr");
        termios::cfmakeraw(&mut tio);
        termios::tcsetattr(&port, SetArg::TCSANOW, &tio).expect("tcsetattr");
        let mut t = PtyTransport { port };
        emcal_ndi::client::Transport::set_baud(&mut t, 9600).expect("9600 baud");
        t
    }
}

impl emcal_ndi::client::Transport for PtyTransport {
    fn write_all(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.port.write_all(bytes)
    }

    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> std::io::Result<usize> {
        use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
        use std::os::fd::AsFd;
        let ms = u16::try_from(timeout.as_millis()).unwrap_or(u16::MAX);
        let mut fds = [PollFd::new(self.port.as_fd(), PollFlags::POLLIN)];
        let _ = poll(&mut fds, PollTimeout::from(ms));
        match self.port.read(buf) {
            Ok(n) => Ok(n),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => Ok(0),
            Err(e) => Err(e),
        }
    }

    fn set_baud(&mut self, bps: u32) -> std::io::Result<()> {
        use nix::sys::termios::{self, BaudRate, SetArg};
        let rate = match bps {
            9600 => BaudRate::B9600,
            19_200 => BaudRate::B19200,
            38_400 => BaudRate::B38400,
            57_600 => BaudRate::B57600,
            115_200 => BaudRate::B115200,
            230_400 => BaudRate::B230400,
            921_600 => BaudRate::B921600,
            _ => {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::Unsupported,
                    format!("{bps} baud on a pty"),
                ));
            }
        };
        let mut tio = termios::tcgetattr(&self.port)?;
        termios::cfsetspeed(&mut tio, rate)?;
        termios::tcsetattr(&self.port, SetArg::TCSADRAIN, &tio)?;
        Ok(())
    }

    fn send_break(&mut self, length: Duration) -> std::io::Result<()> {
        nix::sys::termios::tcflush(&self.port, nix::sys::termios::FlushArg::TCIOFLUSH)?;
        thread::sleep(length);
        Ok(())
    }

    fn clear_input(&mut self) -> std::io::Result<()> {
        nix::sys::termios::tcflush(&self.port, nix::sys::termios::FlushArg::TCIFLUSH)?;
        Ok(())
    }
}
