//! The fuzz entry point of the TOML run configs, shared by the `config` cargo-fuzz target and the replay test
//! (`crates/calico-study/tests/config_fuzz_regressions.rs`): the first byte picks `PretrainConfig`,
//! `FinetuneConfig` or `TableConfig` and whether the first line is a dotted `key=value` override of the type's
//! tiny preset; the rest is parsed and validated through calico-train's `RunConfig`. A config that loads
//! saves and loads back equal. Errors are expected: a document that does not parse gets an error naming it,
//! one that parses but fails its checks gets exactly its `validate` error; a panic is a bug.

use std::path::Path;

use calico_finetune::FinetuneConfig;
use calico_pretrain::PretrainConfig;
use calico_study::TableConfig;
use calico_train::RunConfig;

/// The name errors must carry.
const ORIGIN: &str = "fuzz-config.toml";

/// A type's parse, save and override entry points.
macro_rules! check_config {
    ($ty:ty, $text:expr, $override:expr) => {{
        let origin = Path::new(ORIGIN);
        match <$ty>::from_toml_str($text, origin) {
            Ok(cfg) => {
                let saved = cfg.to_toml().expect("a valid config saves");
                let again = <$ty>::from_toml_str(&saved, origin).expect("a saved config loads");
                assert_eq!(again, cfg, "a config loads back as it was saved");
            }
            Err(e) => match toml::from_str::<$ty>($text) {
                Ok(parsed) => {
                    let checks = parsed
                        .validate()
                        .expect_err("a config that fails to load fails its checks");
                    assert_eq!(
                        checks.to_string(),
                        e.to_string(),
                        "the error is the config's own check"
                    );
                }
                Err(_) => assert!(
                    e.to_string().contains(ORIGIN),
                    "error does not name the document: {e}"
                ),
            },
        }
        if let Some(line) = $override {
            let _ = <$ty>::tiny().with_overrides(&[line]);
        }
    }};
}

/// One config document.
pub fn config(data: &[u8]) {
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    let Ok(text) = std::str::from_utf8(rest) else {
        return;
    };
    let line = (which & 0x10 != 0).then(|| text.lines().next().unwrap_or(""));
    match which % 3 {
        0 => check_config!(PretrainConfig, text, line),
        1 => check_config!(FinetuneConfig, text, line),
        _ => check_config!(TableConfig, text, line),
    }
}

/// Every preset as its run folder's `config.toml` holds it, with its selector byte: the seeds.
pub fn genuine_configs() -> Vec<Vec<u8>> {
    let text = |r: Result<String, String>| r.expect("a preset saves").into_bytes();
    let presets = [
        (
            0u8,
            text(PretrainConfig::tiny().to_toml().map_err(|e| e.to_string())),
        ),
        (
            0,
            text(PretrainConfig::nuscenes().to_toml().map_err(|e| e.to_string())),
        ),
        (
            1,
            text(FinetuneConfig::tiny().to_toml().map_err(|e| e.to_string())),
        ),
        (
            1,
            text(FinetuneConfig::nuscenes().to_toml().map_err(|e| e.to_string())),
        ),
        (2, text(TableConfig::tiny().to_toml().map_err(|e| e.to_string()))),
        (2, text(TableConfig::quick().to_toml().map_err(|e| e.to_string()))),
    ];
    presets
        .into_iter()
        .map(|(which, text)| {
            let mut data = vec![which];
            data.extend(text);
            data
        })
        .collect()
}
