//! `cargo xtask table --quick` as a library call (the quick form of the table study, which CI runs): worlds,
//! every pre-training method, 16 cells, the reports, and a second call that finds everything cached; another
//! recipe in the same folder is refused, as is a finished cell of another config or world; the ablation rows
//! load what their names say. About a minute on two idle cores.

use calico_study::report::read_cells;
use calico_study::{TableConfig, TableObserver, run_table};
use calico_train::{Observer, RunConfig};

struct Quiet;
impl Observer<()> for Quiet {}
impl TableObserver for Quiet {}

#[test]
fn quick_table_runs_end_to_end_and_caches_cells() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = TableConfig::quick();
    let s = run_table(&cfg, dir.path(), &mut Quiet).unwrap();
    assert_eq!(s.cells.len(), cfg.rows.len() * cfg.tasks.len());
    assert!(s.cells.iter().all(|c| c.nds.is_some() || c.miou.is_some()));
    let md = std::fs::read_to_string(dir.path().join("table.md")).unwrap();
    for row in &cfg.rows {
        let line = md
            .lines()
            .find(|l| l.starts_with(&format!("| {} |", row.label())))
            .unwrap();
        assert!(!line.contains('–'), "{line}");
    }
    assert!(dir.path().join("table.png").is_file() && dir.path().join("table_miou.png").is_file());
    let first = read_cells(&dir.path().join("table.json")).unwrap();
    // A second run recomputes nothing and gives the same table.
    let again = run_table(&cfg, dir.path(), &mut Quiet).unwrap();
    assert!(again.pretrain_s < 5.0 && again.finetune_s < 5.0, "{again:?}");
    assert_eq!(read_cells(&dir.path().join("table.json")).unwrap(), first);
    // Another recipe in the same folder is refused.
    let mut other = cfg.clone();
    other.finetune_overrides.push("train.optim.lr=1e-3".into());
    assert!(run_table(&other, dir.path(), &mut Quiet).is_err());
}

#[test]
fn a_finished_cell_with_another_config_is_refused_not_reused() {
    use calico_study::Row;
    let dir = tempfile::tempdir().unwrap();
    let cfg = TableConfig {
        rows: vec![Row::RandLidar],
        tasks: vec![calico_finetune::Task::Detection],
        ..TableConfig::quick()
    };
    let first = run_table(&cfg, dir.path(), &mut Quiet).unwrap();
    assert_eq!(first.cells.len(), 1);
    let cell = std::fs::read_dir(dir.path().join("cells"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    // Cached while its config is the table's.
    let again = run_table(&cfg, dir.path(), &mut Quiet).unwrap();
    assert_eq!(again.cells[0].nds, first.cells[0].nds);
    assert!(again.finetune_s < 1.0, "{again:?}");
    // More seeds in the same folder: the table grows, the finished cell is reused, table.toml follows.
    let grown = TableConfig {
        seeds: vec![cfg.seeds[0], cfg.seeds[0] + 1],
        ..cfg.clone()
    };
    let g = run_table(&grown, dir.path(), &mut Quiet).unwrap();
    assert_eq!(g.cells.len(), 2);
    assert_eq!(g.cells[0].nds, first.cells[0].nds);
    assert_eq!(read_cells(&dir.path().join("table.json")).unwrap().len(), 2);
    let stored = std::fs::read_to_string(dir.path().join("table.toml")).unwrap();
    let stored = TableConfig::from_toml_str(&stored, &dir.path().join("table.toml")).unwrap();
    assert_eq!(stored, grown);
    // Another world is not the same table.
    let mut moved = grown.clone();
    moved.world.seed += 1;
    let err = run_table(&moved, dir.path(), &mut Quiet).unwrap_err().to_string();
    assert!(err.contains("table.toml"), "{err}");
    // The same folders spelt another way (as `cargo xtask finetune --config` records them) are the same run.
    let path = cell.join("config.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let spelt = dir.path().display().to_string();
    assert!(text.contains(&spelt), "{text}");
    let other = text.replace(&spelt, &format!("{spelt}/cells/.."));
    assert_ne!(other, text);
    std::fs::write(&path, &other).unwrap();
    assert_eq!(
        run_table(&cfg, dir.path(), &mut Quiet).unwrap().cells[0].nds,
        first.cells[0].nds
    );
    // A cell that ran another config (as after a preset change) is an error naming it, and is kept.
    std::fs::write(&path, text.replace("max_steps = 2", "max_steps = 3")).unwrap();
    let err = run_table(&cfg, dir.path(), &mut Quiet).unwrap_err().to_string();
    assert!(
        err.contains(&cell.display().to_string()) && err.contains("differs"),
        "{err}"
    );
    assert!(cell.join("summary.json").is_file());
}

#[test]
fn the_ablation_rows_load_what_their_names_say() {
    use calico_models::config::Modality;
    use calico_study::Row;
    let dir = tempfile::tempdir().unwrap();
    let cfg = TableConfig {
        rows: vec![Row::PrcRandCamera, Row::RandCamera, Row::RadCamera],
        tasks: vec![calico_finetune::Task::Detection],
        ..TableConfig::quick()
    };
    let s = run_table(&cfg, dir.path(), &mut Quiet).unwrap();
    assert_eq!(s.cells.len(), 3);
    assert!(s.cells.iter().all(|c| c.nds.is_some()), "{s:?}");
    // RAD (C) needs the CALICO run; PRC + Rand. Init. a PRC-only run whose one stage is a copy of CALICO's.
    let pre = dir.path().join("pretrain");
    let ckpt = |m: &str| std::fs::read(pre.join(m).join("prc/checkpoints/final.safetensors")).unwrap();
    assert_eq!(ckpt("prc"), ckpt("calico"));
    assert!(!pre.join("prc/rad").exists());
    let loaded = |row: Row| -> Vec<String> {
        let dir = calico_study::cell_dir(dir.path(), row, calico_finetune::Task::Detection, 0.5, 0);
        // A random init writes no init.json.
        let Ok(text) = std::fs::read_to_string(dir.join("init.json")) else {
            assert!(dir.join("summary.json").is_file(), "{dir:?}");
            return Vec::new();
        };
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["loaded"]
            .as_array()
            .map(|a| {
                a.iter()
                    .map(|l| l["prefix"].as_str().unwrap().to_string())
                    .collect()
            })
            .unwrap_or_default()
    };
    assert_eq!(loaded(Row::PrcRandCamera), ["encoders.lidar."]);
    assert_eq!(loaded(Row::RadCamera), ["encoders.camera."]);
    assert!(loaded(Row::RandCamera).is_empty());
    // The camera rows are camera-only models on the table's BEV grid (the geometry the RAD encoder learnt).
    for row in [Row::RandCamera, Row::RadCamera] {
        let f = cfg
            .finetune_config(dir.path(), row, calico_finetune::Task::Detection, 0.5, 0)
            .unwrap();
        assert_eq!(f.model.modality, Modality::Camera);
        assert!(f.model.lidar.is_none() && f.model.fuser.is_none());
        let grid = &f.model.camera.as_ref().unwrap().vtransform.grid;
        assert_eq!(grid.x_bound_m, [-51.2, 51.2, 1.6]);
    }
    let names: Vec<&str> = Row::EXTRA.iter().map(|r| r.name()).collect();
    assert_eq!(names, ["prc-randc", "rand-c", "rad-c"]);
    assert!(
        Row::EXTRA
            .iter()
            .all(|r| Row::from_name(r.name()).ok() == Some(*r) && !Row::ALL.contains(r))
    );
}
