//! Data-parallel pre-training through the binary under OpenMPI (built with `--features mpi`; `scripts/mpi-test.sh`):
//! `mpirun -n 2 xtask pretrain` at a global batch of 2 (one keyframe per rank) trains what one process
//! trains at batch 2, writes the same run folder from rank 0 only, and a launch that fails on every rank
//! (a global batch of 3 on 2 ranks) stops with the rank named instead of hanging; `mpirun -n 2 xtask
//! finetune` likewise.
#![cfg(feature = "mpi")]

use std::path::Path;
use std::process::{Command, Output};

use calico_testkit::runs::{files_under, relative_weight_difference};

fn xtask(mpi_ranks: Option<usize>, args: &[&str]) -> Output {
    let bin = env!("CARGO_BIN_EXE_xtask");
    let mut cmd = match mpi_ranks {
        None => Command::new(bin),
        Some(n) => {
            let mut c = Command::new("mpirun");
            c.args([
                "--allow-run-as-root",
                "--oversubscribe",
                "-n",
                &n.to_string(),
                bin,
            ]);
            c
        }
    };
    cmd.args(args)
        .env("CANDLE_NUM_THREADS", "1")
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("the command starts")
}

fn text(out: &Output) -> String {
    format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn path(p: &Path) -> &str {
    p.to_str().expect("a UTF-8 temporary path")
}

fn losses(path: &Path) -> Vec<f64> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"]
                .as_f64()
                .unwrap()
        })
        .collect()
}

/// A synthetic world of `scenes` scenes x 2 keyframes in `world`.
fn synth(world: &Path, scenes: usize) {
    let out = xtask(
        None,
        &[
            "synth",
            "--scenes",
            &scenes.to_string(),
            "--keyframes-per-scene",
            "2",
            "--image-scale",
            "0.25",
            "--out",
            path(world),
        ],
    );
    assert!(out.status.success(), "{}", text(&out));
}

#[test]
fn two_mpi_ranks_train_what_one_process_trains_at_the_same_global_batch() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tmp.path().join("world");
    synth(&world, 2);
    let (one, two) = (tmp.path().join("one"), tmp.path().join("two"));
    let run = |ranks: Option<usize>, dir: &Path, batch: &str| {
        xtask(
            ranks,
            &[
                "pretrain",
                "--data",
                path(&world),
                "--run",
                path(dir),
                "--batch",
                batch,
                "--set",
                "prc.max_steps=2",
                "--set",
                "rad.max_steps=2",
            ],
        )
    };
    let single = run(None, &one, "2");
    assert!(single.status.success(), "{}", text(&single));
    let parallel = run(Some(2), &two, "2");
    let log = text(&parallel);
    assert!(parallel.status.success(), "{log}");
    assert!(
        log.contains("data-parallel pre-training on 2 ranks (mpi backend, launched by mpirun)"),
        "{log}"
    );
    assert_eq!(log.matches("run folder").count(), 1, "only rank 0 prints: {log}");
    assert_eq!(files_under(&one).unwrap(), files_under(&two).unwrap());
    for stage in ["prc", "rad"] {
        let (la, lb) = (
            losses(&one.join(stage).join("metrics.jsonl")),
            losses(&two.join(stage).join("metrics.jsonl")),
        );
        assert_eq!((la.len(), lb.len()), (2, 2));
        let first = if stage == "prc" { 2e-5 } else { 1e-3 };
        assert!(
            (la[0] - lb[0]).abs() <= first * la[0].abs(),
            "{stage}: {la:?} vs {lb:?}"
        );
        assert!(
            (la[1] - lb[1]).abs() <= 1e-3 * la[1].abs(),
            "{stage}: {la:?} vs {lb:?}"
        );
        let ckpt = |d: &Path| d.join(stage).join("checkpoints").join("final.safetensors");
        let rel = relative_weight_difference(&ckpt(&one), &ckpt(&two)).unwrap();
        eprintln!("{stage}: losses {la:?} vs {lb:?}; final weights {rel:e} apart (L2, relative)");
        assert!(rel <= 1e-3, "{stage}: final weights {rel:e} apart");
    }
}

#[test]
fn an_error_on_every_rank_stops_the_launch_with_the_rank_named() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tmp.path().join("world");
    synth(&world, 2);
    let t = std::time::Instant::now();
    let out = xtask(
        Some(2),
        &[
            "pretrain",
            "--data",
            path(&world),
            "--run",
            path(&tmp.path().join("r")),
            "--batch",
            "3",
        ],
    );
    let log = text(&out);
    assert!(!out.status.success(), "{log}");
    assert!(
        log.contains("rank 0 of 2: error") || log.contains("rank 1 of 2: error"),
        "{log}"
    );
    assert!(log.contains("cannot be split equally over 2 ranks"), "{log}");
    assert!(t.elapsed().as_secs() < 120, "took {:?}", t.elapsed());
}

#[test]
fn two_mpi_ranks_fine_tune_what_one_process_fine_tunes_at_the_same_global_batch() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tmp.path().join("world");
    synth(&world, 5);
    let (one, two) = (tmp.path().join("one"), tmp.path().join("two"));
    let run = |ranks: Option<usize>, dir: &Path| {
        xtask(
            ranks,
            &[
                "finetune",
                "--root",
                path(&world),
                "--out",
                path(dir),
                "--max-steps",
                "2",
                "--set",
                "train.batch_size=2",
                "--skip-eval",
            ],
        )
    };
    let single = run(None, &one);
    assert!(single.status.success(), "{}", text(&single));
    let parallel = run(Some(2), &two);
    let log = text(&parallel);
    assert!(parallel.status.success(), "{log}");
    assert!(
        log.contains("data-parallel fine-tuning on 2 ranks (mpi backend, launched by mpirun)"),
        "{log}"
    );
    assert_eq!(log.matches("run folder").count(), 1, "only rank 0 prints: {log}");
    assert_eq!(files_under(&one).unwrap(), files_under(&two).unwrap());
    let (la, lb) = (
        losses(&one.join("metrics.jsonl")),
        losses(&two.join("metrics.jsonl")),
    );
    assert_eq!((la.len(), lb.len()), (2, 2));
    assert!((la[0] - lb[0]).abs() <= 2e-5 * la[0].abs(), "{la:?} vs {lb:?}");
    assert!((la[1] - lb[1]).abs() <= 1e-3 * la[1].abs(), "{la:?} vs {lb:?}");
    let ckpt = |d: &Path| d.join("checkpoints").join("final.safetensors");
    let rel = relative_weight_difference(&ckpt(&one), &ckpt(&two)).unwrap();
    eprintln!("fine-tuning: losses {la:?} vs {lb:?}; final weights {rel:e} apart (L2, relative)");
    assert!(rel <= 1e-3, "final weights {rel:e} apart");
}

#[test]
fn a_single_process_command_under_mpirun_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let out = xtask(
        Some(2),
        &["synth", "--scenes", "1", "--out", path(&tmp.path().join("w"))],
    );
    let log = text(&out);
    assert!(!out.status.success(), "{log}");
    assert!(
        log.contains("`xtask synth` runs in one process, but mpirun started 2 ranks"),
        "{log}"
    );
    assert!(!tmp.path().join("w").exists(), "nothing was written");
}
