//! The TOML run configs on hostile input: the inputs the fuzzer found (`fuzz/regressions/config/`) replayed
//! through the `config` target's own entry point (`fuzz/entries/config.rs`: `PretrainConfig`, `FinetuneConfig`
//! and `TableConfig` through calico-train's config module), then every preset saved and damaged copies of it.

use calico_testkit::fuzz::{damaged_copies, replay_regressions};

#[allow(dead_code)]
#[path = "../../../fuzz/entries/config.rs"]
mod entries;

#[test]
fn config_inputs_replay() {
    if let Err(files) = replay_regressions("config", entries::config) {
        panic!("regression inputs panic again: {files:#?}");
    }
    for genuine in entries::genuine_configs() {
        let (which, text) = genuine.split_first().unwrap();
        for input in damaged_copies(text) {
            for flags in [*which, which | 0x10] {
                let mut data = vec![flags];
                data.extend(&input);
                entries::config(&data);
            }
        }
    }
}
