//! Running the label-efficiency table (the paper's Table 1 in miniature) on the synthetic world: every pre-training
//! method once, then a fine-tune of every row × label fraction × seed for detection and segmentation, and the
//! mean ± spread of NDS, mAP and mIoU over the seeds.
//!
//! Layout of the table folder (every step is cached: a finished world, pre-training stage or cell is never
//! recomputed, an interrupted one resumes from its last checkpoint):
//!
//! ```text
//! <out>/table.toml                    the resolved TableConfig (checked on reuse)
//! <out>/world-train, <out>/world-val  the two generated datasets (pre-training never sees the val world)
//! <out>/pretrain/<method>/            one calico-pretrain run per method
//! <out>/cells/<row>-<task>-f<fraction>-s<seed>/   one fine-tune run folder per cell
//! <out>/table.md, table.json, table.png, table_miou.png   rewritten after every cell
//! ```

use calico_train::RunConfig as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use calico_finetune::{Evaluation, FinetuneConfig, Task};
use calico_pretrain::{Method, Stage};
use calico_train::{Observer, RunOptions, Silent};
use serde::Serialize;

use crate::config::{Row, TableConfig, cell_dir};
use crate::error::{Error, Result};
use crate::report::{CellResult, write_reports};

/// Progress of a table run: the fine-tunes' reports, and the sections of the table.
pub trait TableObserver: Observer<()> {
    /// A section starts (`synthetic worlds`, `pre-training <method>`, `cell i/n ...`).
    fn section(&mut self, _text: &str) {}
}

/// What a table run did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TableSummary {
    /// The table folder.
    pub out: PathBuf,
    /// Cells evaluated (now or before).
    pub cells: Vec<CellResult>,
    /// Wall time of this invocation, seconds.
    pub wall_s: f64,
    /// Seconds spent generating worlds, pre-training, fine-tuning (training + evaluation) in this invocation.
    pub world_s: f64,
    /// Pre-training seconds.
    pub pretrain_s: f64,
    /// Fine-tuning seconds (cells computed now).
    pub finetune_s: f64,
}

/// Runs (or continues) the whole table in `out`.
pub fn run_table(cfg: &TableConfig, out: &Path, observer: &mut dyn TableObserver) -> Result<TableSummary> {
    cfg.validate()?;
    let t0 = Instant::now();
    calico_train::check_output_folder(out, "table.toml")?;
    std::fs::create_dir_all(out).map_err(calico_io::io_err("create folder", out))?;
    calico_io::remove_stale_temporaries(out, 0)?;
    let cfg_path = out.join("table.toml");
    if cfg_path.exists() {
        let stored = TableConfig::load(&cfg_path)?;
        if !stored.shares_runs_with(cfg) {
            return Err(Error::Run {
                path: out.to_path_buf(),
                reason: "table.toml differs from this table's config in the world, the pre-training, the \
                         fine-tune overrides or the head; pick another --out"
                    .into(),
            });
        }
        if &stored != cfg {
            // Same shared runs, another set of cells (more seeds, rows, fractions or tasks): the table grows.
            calico_io::write_atomic(&cfg_path, cfg.to_toml()?.as_bytes())?;
        }
    } else {
        calico_io::write_atomic(&cfg_path, cfg.to_toml()?.as_bytes())?;
    }
    let t = Instant::now();
    observer.section("synthetic worlds");
    ensure_worlds(cfg, out, observer)?;
    let world_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    for m in cfg.methods() {
        observer.section(&format!("pre-training {}", m.name()));
        pretrain(cfg, m, out)?;
    }
    let pretrain_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let cells = cfg.cells();
    let mut results: Vec<CellResult> = Vec::new();
    for (i, &(row, task, fraction, seed)) in cells.iter().enumerate() {
        observer.section(&format!(
            "cell {}/{}: {} {} f{fraction} s{seed}",
            i + 1,
            cells.len(),
            row.label(),
            task.name()
        ));
        let r = run_cell(cfg, out, row, task, fraction, seed, observer)?;
        results.push(r);
        write_reports(cfg, out, &results)?;
    }
    Ok(TableSummary {
        out: out.to_path_buf(),
        cells: results,
        wall_s: t0.elapsed().as_secs_f64(),
        world_s,
        pretrain_s,
        finetune_s: t.elapsed().as_secs_f64(),
    })
}

fn ensure_worlds(cfg: &TableConfig, out: &Path, observer: &mut dyn TableObserver) -> Result<()> {
    let w = &cfg.world;
    for (name, sim) in [("world-train", cfg.train_world()), ("world-val", cfg.val_world())] {
        let root = out.join(name);
        let t = Instant::now();
        if calico_sim::ensure_world(&sim, &root, calico_data::DatasetKind::NuScenes, &|_| {})? {
            observer.message(&format!(
                "wrote {} ({} scenes x {} keyframes) in {:.1} s",
                root.display(),
                sim.scenes,
                w.keyframes_per_scene,
                t.elapsed().as_secs_f64()
            ));
        }
    }
    Ok(())
}

/// Runs (or resumes, or finds finished) the pre-training of `method`. PRC and PRC + BEVDistill start from a
/// copy of the CALICO run's PRC stage: that stage depends only on the seed, the data and the PRC settings,
/// which the runs share, so the copy is exactly what the run would compute.
fn pretrain(cfg: &TableConfig, method: Method, out: &Path) -> Result<()> {
    let pcfg = cfg.pretrain_config(method, out)?;
    let dir = out.join("pretrain").join(method.name());
    let finished = method
        .stages()
        .iter()
        .all(|&s| stage_checkpoint(&dir, s).is_file());
    if finished {
        return Ok(());
    }
    if matches!(method, Method::Prc | Method::PrcBevDistill) {
        let src = out
            .join("pretrain")
            .join(Method::Calico.name())
            .join(Stage::Prc.name());
        let dst = dir.join(Stage::Prc.name());
        if src.join("checkpoints").join("final.safetensors").is_file() && !dst.exists() {
            // The run's config first, as the run itself would write it, so that the folder is a run folder
            // (`calico_train::check_output_folder`) before the stage lands in it.
            let config = dir.join("config.toml");
            if !config.is_file() {
                std::fs::create_dir_all(&dir).map_err(calico_io::io_err("create folder", &dir))?;
                calico_io::write_atomic(&config, pcfg.to_toml()?.as_bytes())?;
            }
            copy_stage(&src, &dst)?;
        }
    }
    calico_pretrain::run(&pcfg, &dir, &RunOptions::resuming(), &mut Silent)?;
    Ok(())
}

fn copy_stage(src: &Path, dst: &Path) -> Result<()> {
    std::fs::create_dir_all(dst.join("checkpoints")).map_err(calico_io::io_err("create folder", dst))?;
    let files = [
        "metrics.jsonl",
        "loss.png",
        "checkpoints/final.safetensors",
        calico_train::STEP_EVENTS,
        calico_train::OUTPUT_EVENTS,
    ];
    for rel in files {
        let (a, b) = (src.join(rel), dst.join(rel));
        if a.is_file() {
            let bytes = std::fs::read(&a).map_err(calico_io::io_err("read", &a))?;
            calico_io::write_atomic(&b, &bytes)?;
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn run_cell(
    cfg: &TableConfig,
    out: &Path,
    row: Row,
    task: Task,
    fraction: f64,
    seed: u64,
    observer: &mut dyn TableObserver,
) -> Result<CellResult> {
    let dir = cell_dir(out, row, task, fraction, seed);
    let fcfg = cfg.finetune_config(out, row, task, fraction, seed)?;
    if let Some(r) = CellResult::read(&dir, row, task, fraction, seed)? {
        // A finished cell counts only if it ran this table's config (the presets may have changed since).
        if !same_run(&FinetuneConfig::load(&dir.join("config.toml"))?, &fcfg) {
            return Err(Error::Run {
                path: dir,
                reason: "holds a finished cell whose config.toml differs from this table's (the presets \
                         changed since it ran); move the cell away or pick another --out"
                    .into(),
            });
        }
        return Ok(r);
    }
    let s = calico_finetune::run(&fcfg, &dir, &RunOptions::resuming(), Evaluation::Run, observer)?;
    let metrics = s.metrics.ok_or_else(|| Error::Run {
        path: dir.clone(),
        reason: "finished without metrics".into(),
    })?;
    Ok(CellResult::new(
        row,
        task,
        fraction,
        seed,
        &metrics,
        s.train_wall_s,
        s.eval_wall_s,
        s.last_loss,
    ))
}

/// Whether two fine-tune configs describe the same run: equal once their dataset, pre-training and backbone-weights
/// paths are resolved (a cell fine-tuned with `--config` records absolute paths, the table relative ones).
fn same_run(a: &FinetuneConfig, b: &FinetuneConfig) -> bool {
    let resolved = |c: &FinetuneConfig| {
        let canon = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
        let mut c = c.clone();
        c.data.root = canon(&c.data.root);
        c.data.eval_root = c.data.eval_root.as_deref().map(canon);
        c.init = c.init.as_deref().map(canon);
        if let Some(b) = c.model.camera.as_mut().and_then(|m| m.backbone_init.as_mut()) {
            b.path = canon(&b.path);
        }
        c
    };
    a == b || resolved(a) == resolved(b)
}

/// The final checkpoint of `stage` in a pre-training run folder.
pub fn stage_checkpoint(run: &Path, stage: Stage) -> PathBuf {
    run.join(stage.name())
        .join("checkpoints")
        .join("final.safetensors")
}
