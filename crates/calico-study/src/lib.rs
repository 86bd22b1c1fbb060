//! Studies over the whole calico pipeline: the paper's label-efficiency table (Table 1 in miniature) and its
//! robustness comparison (Fig. 1 and 2), as resumable experiment folders.
//!
//! # Overview
//! - [`TableConfig`] (strict TOML; [`TableConfig::tiny`], the default table, and [`TableConfig::quick`], a
//!   smoke run): the worlds, the pre-training and fine-tune overrides, the [`Row`]s, label fractions, seeds and
//!   tasks; [`TableConfig::pretrain_config`] / [`TableConfig::finetune_config`] give every run's config.
//! - [`run_table`]: generates the worlds (calico-sim), pre-trains every method once (calico-pretrain),
//!   fine-tunes and evaluates every cell (calico-finetune), and rewrites the reports after every cell:
//!   [`report`] (mean ± std per row and fraction, per class, `table.md`, `table.json`, PNGs) and [`paired`]
//!   (the per-seed differences between rows that test the paper's claims, Student's t and its p-value).
//! - [`robustness`]: the spoofing attack and the corruption sweep (calico-robust) of the table's cells.
//!
//! A key design decision: a study is a folder of ordinary runs. Every world, pre-training run and cell is a
//! run folder of its own, reused when finished (after its config is checked) and resumed when interrupted,
//! so a table grows by more seeds or rows in place, and stopping it at any moment loses no finished work.
//!
//! # Example
//! ```
//! use calico_study::{Row, TableConfig};
//! use calico_train::RunConfig;
//! let quick = TableConfig::quick();
//! assert_eq!(quick.cells().len(), quick.rows.len() * quick.tasks.len());
//! assert_eq!(quick.methods()[0], calico_pretrain::Method::Calico, "CALICO first: others reuse its PRC stage");
//! assert_eq!(Row::from_name("prc-randc")?.label(), "PRC + Rand. Init. (L+C)");
//! let text = quick.to_toml()?;
//! assert_eq!(TableConfig::from_toml_str(&text, std::path::Path::new("table.toml"))?, quick);
//! # Ok::<(), calico_study::Error>(())
//! ```
//!
//! Sibling crates: calico-pretrain and calico-finetune (the runs), calico-robust (attack and corruptions),
//! calico-sim (the worlds), calico-train (run folders and plots).
#![deny(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

mod config;
mod error;
pub mod paired;
pub mod report;
pub mod robustness;
mod run;

pub use config::{Row, TABLE_GEOMETRY, TableConfig, TableWorld, cell_dir, table_map_grid};
pub use error::{Error, Result};
pub use run::{TableObserver, TableSummary, run_table, stage_checkpoint};
