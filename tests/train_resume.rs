//! Resume exactness: `ljepa toy-train` killed with SIGKILL after a checkpoint and resumed with
//! `--resume` ends with the same weights, EMA, optimiser moments, RNG state (bit for bit) and
//! the same metrics file (byte for byte) as an uninterrupted run with the same seed.

mod common;

use std::collections::{BTreeMap, HashMap};
use std::os::unix::process::ExitStatusExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};

use candle_core::Tensor;
use common::*;
use libero_jepa::checkpoint::read_header;

const BASE: &[&str] = &[
    "toy-train",
    "--steps",
    "40",
    "--seed",
    "3",
    "--clip",
    "1.0",
    "--warmup",
    "4",
    "--dropout",
    "0.2",
];

/// Kills the child on drop, so that a failing test leaves no process behind.
struct Guard(Child);
impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn args<'a>(out: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut a = BASE.to_vec();
    a.extend_from_slice(&["--out", out]);
    a.extend_from_slice(extra);
    a
}

fn run_ok(out: &Path, extra: &[&str]) {
    let o = out.to_str().unwrap();
    let (ok, _, err) = run_ljepa(&args(o, extra));
    assert!(ok, "ljepa {:?} failed:\n{err}", args(o, extra));
}

fn spawn(out: &Path, extra: &[&str]) -> Guard {
    let o = out.to_str().unwrap();
    Guard(
        Command::new(ljepa_bin())
            .args(args(o, extra))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn ljepa"),
    )
}

/// Polls (no timing assertion: the loop only guards against a hang) until `cond` holds;
/// panics if the child exits first.
fn wait_for(child: &mut Guard, what: &str, cond: impl Fn() -> bool) {
    for _ in 0..30_000 {
        if cond() {
            return;
        }
        if let Some(st) = child.0.try_wait().unwrap() {
            panic!("ljepa exited ({st}) before {what}");
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    panic!("gave up waiting for {what}");
}

fn kill9(child: &mut Guard) {
    child.0.kill().unwrap(); // SIGKILL on Unix
    let st = child.0.wait().unwrap();
    assert_eq!(st.signal(), Some(9), "not killed by SIGKILL: {st}");
}

struct Ckpt {
    tensors: BTreeMap<String, Vec<u32>>,
    meta: HashMap<String, String>,
}

fn read_ckpt(path: &Path) -> Ckpt {
    let (meta, _) = read_header(path).unwrap();
    let tensors = load(path)
        .into_iter()
        .map(|(n, t): (String, Tensor)| {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            (n, v.iter().map(|x| x.to_bits()).collect())
        })
        .collect();
    Ckpt { tensors, meta }
}

fn train_meta(path: &Path) -> serde_json::Value {
    serde_json::from_str(&read_header(path).unwrap().0["ljepa.train"]).unwrap()
}

fn assert_same_run(a: &Path, b: &Path) {
    let (ca, cb) = (
        read_ckpt(&a.join("checkpoint.safetensors")),
        read_ckpt(&b.join("checkpoint.safetensors")),
    );
    assert_eq!(
        ca.tensors.keys().collect::<Vec<_>>(),
        cb.tensors.keys().collect::<Vec<_>>()
    );
    for (n, v) in &ca.tensors {
        assert!(*v == cb.tensors[n], "tensor `{n}` differs between the runs");
    }
    // Step, RNG position, optimiser step counts, configuration: all equal.
    assert_eq!(ca.meta, cb.meta, "checkpoint metadata differs");
    let ma = std::fs::read(a.join("metrics.jsonl")).unwrap();
    let mb = std::fs::read(b.join("metrics.jsonl")).unwrap();
    assert!(ma == mb, "metrics.jsonl differs between the runs");
}

#[test]
fn sigkill_then_resume_equals_an_uninterrupted_run() {
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("full");
    run_ok(&full, &["--ckpt-every", "10"]);
    let meta = train_meta(&full.join("checkpoint.safetensors"));
    assert_eq!(meta["step"], 40);
    let lines = std::fs::read_to_string(full.join("metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 40);

    // Killed at step 25: its checkpoint is at step 20, and its metrics file already holds
    // lines 21..25 that the resumed run must replace.
    let killed = dir.path().join("killed");
    let mut child = spawn(&killed, &["--ckpt-every", "10", "--wait-at-step", "25"]);
    wait_for(&mut child, "step 25", || killed.join(".waiting").exists());
    kill9(&mut child);
    let ck = killed.join("checkpoint.safetensors");
    assert_eq!(
        train_meta(&ck)["step"],
        20,
        "the checkpoint before the kill"
    );
    assert_eq!(
        std::fs::read_to_string(killed.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .count(),
        25
    );
    run_ok(&killed, &["--ckpt-every", "10", "--resume"]);
    assert_same_run(&full, &killed);

    // The comparison can fail: another seed ends elsewhere.
    let other = dir.path().join("other");
    let o = other.to_str().unwrap();
    let mut a = args(o, &["--ckpt-every", "10"]);
    let i = a.iter().position(|x| *x == "--seed").unwrap();
    a[i + 1] = "4";
    assert!(run_ljepa(&a).0);
    let (x, y) = (
        read_ckpt(&full.join("checkpoint.safetensors")),
        read_ckpt(&other.join("checkpoint.safetensors")),
    );
    assert_ne!(x.tensors["fc1.weight"], y.tensors["fc1.weight"]);
}

#[test]
fn sigkill_at_any_moment_then_resume_equals_an_uninterrupted_run() {
    // Killed as soon as the first checkpoint is seen, wherever the process is then (possibly
    // in the middle of writing a later checkpoint or a metrics line).
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("full");
    run_ok(&full, &["--ckpt-every", "3"]);
    let killed = dir.path().join("killed");
    let mut child = spawn(&killed, &["--ckpt-every", "3"]);
    wait_for(&mut child, "the first checkpoint", || {
        killed.join("checkpoint.safetensors").exists()
    });
    let _ = child.0.kill();
    let _ = child.0.wait();
    run_ok(&killed, &["--ckpt-every", "3", "--resume"]);
    assert_same_run(&full, &killed);
}

#[test]
fn resume_refuses_other_options_and_is_a_no_op_when_done() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    run_ok(&run, &["--ckpt-every", "10"]);
    let o = run.to_str().unwrap();
    let ck = run.join("checkpoint.safetensors");
    let before = read_ckpt(&ck);
    let metrics = std::fs::read(run.join("metrics.jsonl")).unwrap();

    // Without --resume, an existing run is not overwritten.
    let (ok, _, err) = run_ljepa(&args(o, &["--ckpt-every", "10"]));
    assert!(
        !ok && err.contains("--resume") && err.contains(&ck.display().to_string()),
        "{err}"
    );
    // Other options: refused, naming the file and what differs.
    let (ok, _, err) = run_ljepa(&args(o, &["--ckpt-every", "10", "--resume", "--lr", "0.1"]));
    assert!(
        !ok && err.contains(&ck.display().to_string()) && err.contains("training options"),
        "{err}"
    );
    // The loop's own settings are checked too: --clip and --warmup are also in the toy's
    // training options, so take the error of either.
    let mut a = args(o, &["--ckpt-every", "10", "--resume"]);
    let i = a.iter().position(|x| *x == "--clip").unwrap();
    a[i + 1] = "2.0";
    let (ok, _, err) = run_ljepa(&a);
    assert!(!ok && err.contains(&ck.display().to_string()), "{err}");
    // A finished run resumed: nothing changes.
    run_ok(&run, &["--ckpt-every", "10", "--resume"]);
    let after = read_ckpt(&ck);
    assert!(before.tensors == after.tensors && before.meta == after.meta);
    assert!(metrics == std::fs::read(run.join("metrics.jsonl")).unwrap());

    // A damaged checkpoint: refused, naming the file.
    let bytes = std::fs::read(&ck).unwrap();
    std::fs::write(&ck, &bytes[..bytes.len() / 2]).unwrap();
    let (ok, _, err) = run_ljepa(&args(o, &["--ckpt-every", "10", "--resume"]));
    assert!(!ok && err.contains(&ck.display().to_string()), "{err}");
}
