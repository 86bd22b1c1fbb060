//! Pinned Python virtualenvs for the opt-in oracle tests, created once under `<target>/py/<name>` and reused.

use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use calico_io::io_err;

use crate::error::{Error, Result};

/// The environment variable that turns the Python oracle tests on: `CALICO_PYTHON_TESTS=1`.
pub const ENABLE_VAR: &str = "CALICO_PYTHON_TESTS";

/// The file a finished environment holds; its text is the environment's manifest (what was installed).
const MARKER: &str = ".calico-testkit";

/// True when `CALICO_PYTHON_TESTS=1`; otherwise prints `skipped: set CALICO_PYTHON_TESTS=1 to <what>` to
/// stderr and returns false, so the calling test returns early and says why.
pub fn python_tests_enabled(what: &str) -> bool {
    if std::env::var(ENABLE_VAR).as_deref() == Ok("1") {
        return true;
    }
    eprintln!("skipped: set {ENABLE_VAR}=1 to {what}");
    false
}

/// The workspace's `target/` folder: `CARGO_TARGET_DIR` when it is an absolute path, else `<workspace>/target`.
pub fn target_dir() -> PathBuf {
    match std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from) {
        Some(dir) if dir.is_absolute() => dir,
        _ => {
            let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
            manifest.ancestors().nth(2).unwrap_or(manifest).join("target")
        }
    }
}

/// A Python virtualenv with pinned packages, created on first use under `<target>/py/<name>` and reused while
/// its manifest (the requirements) is unchanged.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PythonEnv {
    /// The folder name under `<target>/py/` (a plain name: no separators, not `.` or `..`).
    pub name: &'static str,
    /// Installed with `pip install` (pinned, `name==version`).
    pub requirements: &'static [&'static str],
    /// Installed afterwards with `pip install --no-deps` (a wheel whose own pins do not resolve).
    pub no_deps: &'static [&'static str],
    /// Wheels (`name==version`) downloaded without dependencies and unzipped into
    /// [`PythonEnv::unzipped_dir`], for a `PYTHONPATH` that holds their pure-Python modules only.
    pub unzipped_wheels: &'static [&'static str],
}

impl PythonEnv {
    /// An environment with `pip install` requirements only.
    pub const fn new(name: &'static str, requirements: &'static [&'static str]) -> Self {
        PythonEnv {
            name,
            requirements,
            no_deps: &[],
            unzipped_wheels: &[],
        }
    }

    /// The same environment with packages installed with `--no-deps` after the requirements.
    pub const fn with_no_deps(self, no_deps: &'static [&'static str]) -> Self {
        PythonEnv { no_deps, ..self }
    }

    /// The same environment with wheels unzipped into [`PythonEnv::unzipped_dir`].
    pub const fn with_unzipped_wheels(self, unzipped_wheels: &'static [&'static str]) -> Self {
        PythonEnv {
            unzipped_wheels,
            ..self
        }
    }

    /// The virtualenv folder, `<target>/py/<name>`.
    pub fn dir(&self) -> PathBuf {
        target_dir().join("py").join(self.name)
    }

    /// The folder the [`PythonEnv::unzipped_wheels`] are unzipped into (put it on `PYTHONPATH`).
    pub fn unzipped_dir(&self) -> PathBuf {
        self.dir().join("wheel-unzipped")
    }

    /// The environment's interpreter, creating the environment first if it is missing or its manifest changed.
    /// Concurrent callers (test threads, test binaries) wait on a lock file beside the folder.
    pub fn python(&self) -> Result<PathBuf> {
        self.python_in(&target_dir().join("py"))
    }

    /// [`PythonEnv::python`] with the environments' parent folder `root` instead of `<target>/py`.
    fn python_in(&self, root: &Path) -> Result<PathBuf> {
        let plain = !self.name.is_empty() && self.name != "." && self.name != "..";
        if !plain || self.name.contains(['/', '\\']) {
            return Err(Error::Requirement {
                venv: root.to_path_buf(),
                requirement: self.name.into(),
                reason: "the environment name must be a plain folder name".into(),
            });
        }
        fs::create_dir_all(root).map_err(io_err("create folder", root))?;
        let lock_path = root.join(format!("{}.lock", self.name));
        let lock = File::create(&lock_path).map_err(io_err("create", &lock_path))?;
        lock.lock().map_err(io_err("lock", &lock_path))?;
        let dir = root.join(self.name);
        let python = dir.join("bin").join("python");
        let marker = dir.join(MARKER);
        let ready = python.exists() && fs::read_to_string(&marker).is_ok_and(|m| m == self.manifest());
        if !ready {
            self.set_up(&dir, &python)?;
            fs::write(&marker, self.manifest()).map_err(io_err("write", &marker))?;
        }
        Ok(python)
    }

    /// What the environment holds, one line per step; a change re-runs the setup.
    fn manifest(&self) -> String {
        let mut text = String::from("calico-testkit python env v1\n");
        for (step, list) in [
            ("install", self.requirements),
            ("install --no-deps", self.no_deps),
            ("unzip", self.unzipped_wheels),
        ] {
            for requirement in list {
                text.push_str(&format!("{step} {requirement}\n"));
            }
        }
        text
    }

    /// Creates the virtualenv (unless its interpreter exists) and installs every step; pip skips what is there.
    fn set_up(&self, dir: &Path, python: &Path) -> Result<()> {
        if !python.exists() {
            run(Command::new("python3").args(["-m", "venv"]).arg(dir))?;
        }
        let pip = |extra: &[&str], list: &[&str]| -> Result<()> {
            if list.is_empty() {
                return Ok(());
            }
            let mut cmd = Command::new(python);
            cmd.args(["-m", "pip", "install", "--quiet"])
                .args(extra)
                .args(list);
            run(&mut cmd).map(drop)
        };
        pip(&[], self.requirements)?;
        pip(&["--no-deps"], self.no_deps)?;
        for spec in self.unzipped_wheels {
            unzip_wheel(dir, python, spec)?;
        }
        Ok(())
    }
}

/// Downloads the wheel `spec` (`name==version`) into `<dir>/wheel` and unzips it into `<dir>/wheel-unzipped`.
fn unzip_wheel(dir: &Path, python: &Path, spec: &str) -> Result<()> {
    let bad = |reason: String| Error::Requirement {
        venv: dir.to_path_buf(),
        requirement: spec.into(),
        reason,
    };
    let prefix =
        wheel_prefix(spec).ok_or_else(|| bad("an unzipped wheel must be pinned as name==version".into()))?;
    let wheels = dir.join("wheel");
    run(Command::new(python)
        .args(["-m", "pip", "download", "--quiet", "--no-deps", "-d"])
        .arg(&wheels)
        .arg(spec))?;
    let entries = fs::read_dir(&wheels).map_err(io_err("list", &wheels))?;
    let wheel = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().to_lowercase())
                .unwrap_or_default();
            name.starts_with(&prefix) && name.ends_with(".whl")
        })
        .ok_or_else(|| {
            bad(format!(
                "no {prefix}*.whl in {} after pip download",
                wheels.display()
            ))
        })?;
    let site = dir.join("wheel-unzipped");
    run(Command::new(python)
        .args(["-m", "zipfile", "-e"])
        .arg(&wheel)
        .arg(&site))?;
    Ok(())
}

/// The lowercase file-name prefix of the wheel of `name==version` (`name` normalised as wheel names are:
/// runs of `-`, `_`, `.` become one `_`), or `None` when `spec` is not pinned.
fn wheel_prefix(spec: &str) -> Option<String> {
    let (name, version) = spec.split_once("==")?;
    let (name, version) = (name.trim(), version.trim());
    if name.is_empty() || version.is_empty() {
        return None;
    }
    let mut normal = String::new();
    for c in name.to_lowercase().chars() {
        if matches!(c, '-' | '_' | '.') {
            if !normal.ends_with('_') {
                normal.push('_');
            }
        } else {
            normal.push(c);
        }
    }
    Some(format!("{normal}-{version}-"))
}

/// Runs `cmd` to completion with its output captured; an exit status other than success is an
/// [`Error::Command`] with the status and the last 40 lines of stdout and stderr.
pub fn run(cmd: &mut Command) -> Result<Output> {
    let command = format!("{cmd:?}");
    let failed = |reason: String| Error::Command {
        command: command.clone(),
        reason,
    };
    let out = cmd.output().map_err(|e| failed(e.to_string()))?;
    if out.status.success() {
        return Ok(out);
    }
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<&str> = text.lines().collect();
    let tail = lines[lines.len().saturating_sub(40)..].join("\n");
    Err(failed(format!("{}\n{tail}", out.status)))
}

#[cfg(test)]
mod tests {
    use super::*;

    const TINY: PythonEnv = PythonEnv::new("tiny", &[]);

    #[test]
    fn wheel_prefixes_follow_wheel_name_normalisation() {
        assert_eq!(
            wheel_prefix("waymo-open-dataset-tf-2-12-0==1.6.7").as_deref(),
            Some("waymo_open_dataset_tf_2_12_0-1.6.7-")
        );
        assert_eq!(
            wheel_prefix("Py.YAML__x == 6.0").as_deref(),
            Some("py_yaml_x-6.0-")
        );
        assert_eq!(wheel_prefix("numpy"), None);
        assert_eq!(wheel_prefix("numpy>=2"), None);
        assert_eq!(wheel_prefix("==1.0"), None);
    }

    #[test]
    fn the_manifest_names_every_step() {
        let env = PythonEnv::new("x", &["a==1", "b==2"])
            .with_no_deps(&["c==3"])
            .with_unzipped_wheels(&["d==4"]);
        let m = env.manifest();
        for line in [
            "install a==1",
            "install b==2",
            "install --no-deps c==3",
            "unzip d==4",
        ] {
            assert!(m.lines().any(|l| l == line), "{line} missing in {m}");
        }
        assert_ne!(m, PythonEnv::new("x", &["a==1", "b==3"]).manifest());
        assert_eq!(env.dir().file_name().and_then(|n| n.to_str()), Some("x"));
    }

    #[test]
    fn a_ready_environment_is_reused_without_running_anything() {
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("tiny");
        fs::create_dir_all(dir.join("bin")).unwrap();
        // Not an interpreter: any attempt to run it (or to set the environment up) would fail.
        fs::write(dir.join("bin/python"), b"not python").unwrap();
        fs::write(dir.join(MARKER), TINY.manifest()).unwrap();
        assert_eq!(TINY.python_in(root.path()).unwrap(), dir.join("bin/python"));
    }

    #[test]
    fn names_that_are_not_plain_folders_are_refused() {
        let root = tempfile::tempdir().unwrap();
        for name in ["", ".", "..", "a/b", "../escape"] {
            let err = PythonEnv::new(name, &[]).python_in(root.path()).unwrap_err();
            assert!(matches!(err, Error::Requirement { .. }), "{name}: {err}");
        }
        assert_eq!(fs::read_dir(root.path()).unwrap().count(), 0);
    }

    #[test]
    fn a_failing_command_reports_its_status_and_output() {
        let out = run(Command::new("sh").args(["-c", "echo fine"])).unwrap();
        assert_eq!(out.stdout, b"fine\n");
        let err = run(Command::new("sh").args(["-c", "echo boom >&2; exit 3"])).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("boom") && text.contains("exit status: 3") && text.contains("sh"),
            "{text}"
        );
        let err = run(&mut Command::new("/nonexistent/calico-testkit")).unwrap_err();
        assert!(err.to_string().contains("nonexistent"), "{err}");
    }

    #[test]
    fn creates_a_real_virtualenv_once() {
        if !python_tests_enabled("create a real virtualenv with python3 -m venv") {
            return;
        }
        let root = tempfile::tempdir().unwrap();
        let python = TINY.python_in(root.path()).unwrap();
        let out = Command::new(&python)
            .args(["-c", "import sys; print(sys.prefix)"])
            .output()
            .unwrap();
        assert!(out.status.success());
        let prefix = String::from_utf8(out.stdout).unwrap();
        assert_eq!(Path::new(prefix.trim()), root.path().join("tiny"));
        let marker = root.path().join("tiny").join(MARKER);
        assert_eq!(fs::read_to_string(&marker).unwrap(), TINY.manifest());
        assert_eq!(TINY.python_in(root.path()).unwrap(), python);
    }
}
