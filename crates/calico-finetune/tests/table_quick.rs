//! `cargo xtask table --quick` as a library call: worlds, every pre-training method, 16 cells, the reports, and
//! a second call that finds everything cached. Ignored by default: it takes about a minute on two idle cores
//! and several under load (run with `cargo test -p calico-finetune --test table_quick -- --ignored`).

use calico_finetune::table::{TableConfig, TableObserver, run_table};
use calico_finetune::{Observer, read_cells};

struct Quiet;
impl Observer for Quiet {}
impl TableObserver for Quiet {}

#[test]
#[ignore = "about a minute on two idle cores (the whole quick table)"]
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
    // Another config in the same folder is refused.
    let mut other = cfg.clone();
    other.seeds = vec![5];
    assert!(run_table(&other, dir.path(), &mut Quiet).is_err());
}
