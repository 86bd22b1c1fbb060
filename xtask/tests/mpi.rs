//! Data-parallel pre-training through the binary under OpenMPI (built with `--features mpi`; `scripts/mpi-test.sh`):
//! `mpirun -n 2 xtask pretrain` at a global batch of 2 (one keyframe per rank) trains what one process
//! trains at batch 2, writes the same run folder from rank 0 only, and a launch that fails on every rank
//! (a global batch of 3 on 2 ranks) stops with the rank named instead of hanging.
#![cfg(feature = "mpi")]

use std::path::Path;
use std::process::{Command, Output};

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

fn model_weights(path: &Path) -> Vec<(String, Vec<f32>)> {
    let tensors = candle_core::safetensors::load(path, &candle_core::Device::Cpu).unwrap();
    let mut out: Vec<(String, Vec<f32>)> = tensors
        .into_iter()
        .filter(|(k, _)| k.starts_with("model."))
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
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

fn files_of(root: &Path) -> Vec<String> {
    fn walk(dir: &Path, root: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            match p.is_dir() {
                true => walk(&p, root, out),
                false => out.push(p.strip_prefix(root).unwrap().display().to_string()),
            }
        }
    }
    let mut out = Vec::new();
    walk(root, root, &mut out);
    out.sort();
    out
}

/// A synthetic world of 2 scenes x 2 keyframes in `world`.
fn synth(world: &Path) {
    let out = xtask(
        None,
        &[
            "synth",
            "--scenes",
            "2",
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
    synth(&world);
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
    assert_eq!(files_of(&one), files_of(&two));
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
        let (wa, wb) = (model_weights(&ckpt(&one)), model_weights(&ckpt(&two)));
        let (mut diff, mut norm) = (0f64, 0f64);
        for ((ka, x), (kb, y)) in wa.iter().zip(&wb) {
            assert_eq!(ka, kb);
            for (p, q) in x.iter().zip(y) {
                diff += f64::from(p - q).powi(2);
                norm += f64::from(*p).powi(2);
            }
        }
        let rel = (diff / norm).sqrt();
        eprintln!("{stage}: losses {la:?} vs {lb:?}; final weights {rel:e} apart (L2, relative)");
        assert!(rel <= 1e-3, "{stage}: final weights {rel:e} apart");
    }
}

#[test]
fn an_error_on_every_rank_stops_the_launch_with_the_rank_named() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tmp.path().join("world");
    synth(&world);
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
