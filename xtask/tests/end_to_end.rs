//! The commands as a user runs them, through the `xtask` binary, on a tiny synthetic world: `synth` → `info` →
//! `pool` → `pretrain` (both CALICO stages, two steps each) → `finetune` from that run → `eval --run`, then a
//! second `pretrain` into the same folder (refused) and a `--resume` of the finished run (nothing to do).

use std::path::Path;
use std::process::{Command, Output};

fn xtask(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_xtask"))
        .args(args)
        .env("CANDLE_NUM_THREADS", "1")
        .output()
        .expect("the xtask binary starts")
}

/// Runs `xtask args`, asserts it succeeded and returns its standard output.
fn ok(args: &[&str]) -> String {
    let out = xtask(args);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(out.status.success(), "xtask {args:?} failed:\n{stdout}\n{stderr}");
    stdout
}

/// The first JSON object of `text` (commands print a few lines around it).
fn json_of(text: &str) -> serde_json::Value {
    let start = text.find('{').expect("a JSON object");
    let end = text.rfind('}').expect("a JSON object");
    serde_json::from_str(&text[start..=end]).expect("valid JSON")
}

fn path(p: &Path) -> &str {
    p.to_str().expect("a UTF-8 temporary path")
}

#[test]
fn synth_info_pool_pretrain_finetune_eval_through_the_binary() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tmp.path().join("world");
    let out = ok(&[
        "synth",
        "--scenes",
        "3",
        "--keyframes-per-scene",
        "2",
        "--val-every",
        "3",
        "--image-scale",
        "0.25",
        "--out",
        path(&world),
    ]);
    assert!(out.contains("3 scenes, 6 samples"), "{out}");

    let info = json_of(&ok(&[
        "info",
        "--root",
        path(&world),
        "--version",
        "v1.0-trainval",
    ]));
    assert_eq!(info["scenes"], 3);
    assert_eq!(info["samples"], 6);

    let manifest = json_of(&ok(&[
        "pool",
        "--root",
        path(&world),
        "--version",
        "v1.0-trainval",
    ]));
    assert_eq!(
        (manifest["keyframes"].as_u64(), manifest["failed"].as_u64()),
        (Some(6), Some(0))
    );
    assert!(manifest["regions_per_frame_mean"].as_f64().unwrap() > 1.0);
    let again = json_of(&ok(&[
        "pool",
        "--root",
        path(&world),
        "--version",
        "v1.0-trainval",
    ]));
    assert_eq!(again["cached"], 6, "the second pool reads the cache");

    let run = tmp.path().join("pre");
    let steps = ["--set", "prc.max_steps=2", "--set", "rad.max_steps=2"];
    let mut pretrain = vec!["pretrain", "--data", path(&world), "--run", path(&run)];
    pretrain.extend(steps);
    let out = ok(&pretrain);
    assert!(
        out.contains("prc checkpoint:") && out.contains("rad checkpoint:"),
        "{out}"
    );
    for file in [
        "config.toml",
        "summary.json",
        "encoders.json",
        "losses.png",
        "prc/metrics.jsonl",
    ] {
        assert!(run.join(file).is_file(), "{file}");
    }
    let refused = xtask(&pretrain);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("already holds a run"));
    let resumed = ok(&["pretrain", "--resume", path(&run)]);
    assert!(resumed.contains("prc"), "{resumed}");

    let ft = tmp.path().join("ft");
    ok(&[
        "finetune",
        "--root",
        path(&world),
        "--init",
        path(&run),
        "--max-steps",
        "2",
        "--out",
        path(&ft),
    ]);
    let init = json_of(&std::fs::read_to_string(ft.join("init.json")).unwrap());
    assert_eq!(init["method"], "calico");
    assert_eq!(init["loaded"][0]["prefix"], "encoders.lidar.");
    let metrics = json_of(&std::fs::read_to_string(ft.join("metrics.json")).unwrap());
    let evaluated = json_of(&ok(&["eval", "--run", path(&ft)]));
    assert_eq!(
        evaluated, metrics,
        "eval --run scores the run as the fine-tune did"
    );
}
