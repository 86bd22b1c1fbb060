//! Strict TOML configs for any serde config type: parse, load, serialise, and dotted `key=value` overrides.
//!
//! This is the one implementation behind `PretrainConfig` and `FinetuneConfig` (and any other run config):
//! the config type brings `#[serde(deny_unknown_fields)]` and its own range check (`validate`), these functions
//! bring the TOML round trip and the overrides. An override is applied to the config's TOML table and the
//! result is deserialised strictly again, so an unknown key (a typo) fails instead of being ignored.

use std::path::Path;
use std::str::FromStr;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use calico_io::io_err;

use crate::error::{Error, Result};

/// The named presets of every run config (pre-training, fine-tuning).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Preset {
    /// CPU-sized: the built-in synthetic world, small encoders; a whole default run takes minutes.
    Tiny,
    /// The paper's setup on nuScenes (docs/method.md §2, §4.6, §11).
    Nuscenes,
}

impl FromStr for Preset {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "tiny" => Ok(Preset::Tiny),
            "nuscenes" => Ok(Preset::Nuscenes),
            _ => Err(Error::InvalidArgument(format!(
                "unknown preset `{s}` (expected tiny or nuscenes)"
            ))),
        }
    }
}

/// A strict TOML run config (`PretrainConfig`, `FinetuneConfig`, `TableConfig`): the type brings
/// `#[serde(deny_unknown_fields)]` and [`RunConfig::validate`]; parsing, loading, printing and overrides are
/// provided here, once.
pub trait RunConfig: Serialize + DeserializeOwned + Sized {
    /// The error the config's checks return (its crate's `Error`).
    type Error: From<Error>;

    /// Checks the ranges and combinations that the types alone cannot.
    fn validate(&self) -> Result<(), Self::Error>;

    /// Parses a TOML document (`origin` names it in errors) and validates it; unknown keys are refused.
    fn from_toml_str(text: &str, origin: &Path) -> Result<Self, Self::Error> {
        from_toml_str(text, origin, Self::validate)
    }

    /// Reads a TOML file and validates it.
    fn load(path: &Path) -> Result<Self, Self::Error> {
        load(path, Self::validate)
    }

    /// The config as a TOML document.
    fn to_toml(&self) -> Result<String, Self::Error> {
        Ok(to_toml(self)?)
    }

    /// Applies `key=value` overrides with dotted keys (`train.epochs=3`, `data.root="/data/nuscenes"`); values
    /// are TOML, and a value that does not parse as TOML is taken as a string. The result is deserialised
    /// strictly and validated again, so an unknown key fails.
    fn with_overrides<S: AsRef<str>>(&self, overrides: &[S]) -> Result<Self, Self::Error> {
        with_overrides(self, overrides, Self::validate)
    }
}

/// Parses a TOML document into `T` (`origin` names it in errors), then runs `validate` on it.
///
/// Unknown keys are refused where `T` denies them ([`Error::BadConfig`] names `origin` and the key).
pub fn from_toml_str<T, E>(
    text: &str,
    origin: &Path,
    validate: impl FnOnce(&T) -> Result<(), E>,
) -> Result<T, E>
where
    T: DeserializeOwned,
    E: From<Error>,
{
    let cfg: T = toml::from_str(text).map_err(|e| Error::BadConfig {
        path: origin.to_path_buf(),
        reason: e.to_string(),
    })?;
    validate(&cfg)?;
    Ok(cfg)
}

/// Reads a TOML file into `T` and runs `validate` on it (see [`from_toml_str`]).
pub fn load<T, E>(path: &Path, validate: impl FnOnce(&T) -> Result<(), E>) -> Result<T, E>
where
    T: DeserializeOwned,
    E: From<Error>,
{
    let text = std::fs::read_to_string(path)
        .map_err(io_err("read", path))
        .map_err(Error::from)?;
    from_toml_str(&text, path, validate)
}

/// `value` as a pretty-printed TOML document.
pub fn to_toml<T: Serialize>(value: &T) -> Result<String> {
    toml::to_string_pretty(value).map_err(|e| Error::BadConfig {
        path: "<memory>".into(),
        reason: e.to_string(),
    })
}

/// `value` with `key=value` overrides applied (see [`apply_overrides`]), deserialised strictly again and
/// checked with `validate`; an unknown key fails as [`Error::BadConfig`] of `<overrides>`.
pub fn with_overrides<T, S, E>(
    value: &T,
    overrides: &[S],
    validate: impl FnOnce(&T) -> Result<(), E>,
) -> Result<T, E>
where
    T: Serialize + DeserializeOwned,
    S: AsRef<str>,
    E: From<Error>,
{
    let table = toml::Table::try_from(value).map_err(|e| Error::BadConfig {
        path: "<memory>".into(),
        reason: e.to_string(),
    })?;
    let table = apply_overrides(table, overrides)?;
    let cfg: T = table.try_into().map_err(|e: toml::de::Error| Error::BadConfig {
        path: "<overrides>".into(),
        reason: e.to_string(),
    })?;
    validate(&cfg)?;
    Ok(cfg)
}

/// Applies `key=value` overrides with dotted keys (`prc.epochs=3`, `data.root=/data/nuscenes`) to a TOML
/// table, in order. Values are TOML (`3`, `1e-3`, `true`, `[0.9, 1.1]`, `"text"`); a value that does not
/// parse as TOML is taken as a string. Every table on a key's path must exist; the last segment is set
/// whether or not it exists (the strict deserialisation that follows refuses a key the type does not know).
/// A malformed override is an [`Error::BadOverride`] that names it as given.
pub fn apply_overrides<S: AsRef<str>>(mut table: toml::Table, overrides: &[S]) -> Result<toml::Table> {
    for raw in overrides {
        let raw = raw.as_ref();
        let bad = |reason: String| Error::BadOverride {
            text: raw.into(),
            reason,
        };
        let (key, value) = raw
            .split_once('=')
            .ok_or_else(|| bad("expected key=value".into()))?;
        set_dotted(&mut table, key.trim(), parse_value(value.trim())).map_err(bad)?;
    }
    Ok(table)
}

/// A TOML value from override text; text that is not TOML is a string.
fn parse_value(raw: &str) -> toml::Value {
    match format!("v = {raw}").parse::<toml::Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or_else(|| toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    }
}

/// Sets `key` (dotted) in `table`; every parent must be an existing table. The error is the reason.
fn set_dotted(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<(), String> {
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err("empty key segment".into());
    }
    let (leaf, parents) = parts.split_last().ok_or("empty key")?;
    let mut cur = table;
    for (i, p) in parents.iter().enumerate() {
        cur = match cur.get_mut(*p) {
            Some(toml::Value::Table(t)) => t,
            Some(_) => return Err(format!("`{}` is not a table", parts[..=i].join("."))),
            None => return Err(format!("unknown key `{}`", parts[..=i].join("."))),
        };
    }
    cur.insert((*leaf).to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use serde::Deserialize;

    use super::*;

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        epochs: u32,
        lr: f64,
        scale_range: [f64; 2],
    }

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Cfg {
        name: String,
        root: PathBuf,
        limit: Option<u32>,
        train: Inner,
    }

    fn cfg() -> Cfg {
        Cfg {
            name: "run".into(),
            root: PathBuf::from("data"),
            limit: None,
            train: Inner {
                epochs: 1,
                lr: 1e-3,
                scale_range: [0.9, 1.1],
            },
        }
    }

    fn positive_epochs(c: &Cfg) -> Result<()> {
        if c.train.epochs == 0 {
            return Err(Error::InvalidArgument("train.epochs must be at least 1".into()));
        }
        Ok(())
    }

    fn apply(overrides: &[&str]) -> Result<Cfg> {
        with_overrides(&cfg(), overrides, positive_epochs)
    }

    #[test]
    fn nested_keys_arrays_strings_and_numbers() {
        let c = apply(&[
            "train.epochs=3",
            "train.lr=2e-4",
            "train.scale_range=[0.5, 2.0]",
            "name=\"quoted\"",
            "root=/x/y",
            "limit=4",
        ])
        .unwrap();
        assert_eq!(
            c.train,
            Inner {
                epochs: 3,
                lr: 2e-4,
                scale_range: [0.5, 2.0]
            }
        );
        assert_eq!(
            (c.name.as_str(), c.root.as_path(), c.limit),
            ("quoted", Path::new("/x/y"), Some(4))
        );
        // A number where a string is expected is refused; unquoted text that is not TOML is a string.
        let err = apply(&["name=3"]).unwrap_err().to_string();
        assert!(err.contains("<overrides>") && err.contains("name"), "{err}");
        assert_eq!(apply(&["name=ab-c"]).unwrap().name, "ab-c");
        // A string where a number is expected is refused.
        assert!(apply(&["train.epochs=\"3\""]).is_err());
        // Later overrides win; spaces around `=` are trimmed.
        assert_eq!(
            apply(&["train.epochs=2", " train.epochs = 5 "])
                .unwrap()
                .train
                .epochs,
            5
        );
    }

    #[test]
    fn unknown_keys_are_refused() {
        let err = apply(&["train.epochz=3"]).unwrap_err().to_string();
        assert!(err.contains("epochz"), "{err}");
        let err = apply(&["nope.epochs=3"]).unwrap_err().to_string();
        assert!(
            err.contains("`nope.epochs=3`") && err.contains("unknown key `nope`"),
            "{err}"
        );
        let err = apply(&["name.first=a"]).unwrap_err().to_string();
        assert!(err.contains("`name` is not a table"), "{err}");
    }

    #[test]
    fn malformed_overrides_name_themselves() {
        for bad in ["train.epochs", "train..epochs=3", "=3", ".epochs=3"] {
            let err = apply(&[bad]).unwrap_err();
            assert!(matches!(err, Error::BadOverride { .. }), "{bad}: {err}");
            assert!(err.to_string().contains(&format!("`{bad}`")), "{bad}: {err}");
        }
    }

    #[test]
    fn validate_runs_after_overrides_and_parsing() {
        let err = apply(&["train.epochs=0"]).unwrap_err();
        assert!(matches!(err, Error::InvalidArgument(_)), "{err}");
        let text = to_toml(&cfg()).unwrap();
        assert_eq!(
            from_toml_str(&text, Path::new("c.toml"), positive_epochs).unwrap(),
            cfg()
        );
        let zero = text.replace("epochs = 1", "epochs = 0");
        assert_ne!(zero, text);
        assert!(from_toml_str(&zero, Path::new("c.toml"), positive_epochs).is_err());
    }

    #[test]
    fn toml_round_trips_and_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("config.toml");
        std::fs::write(&path, to_toml(&cfg()).unwrap()).unwrap();
        assert_eq!(load(&path, positive_epochs).unwrap(), cfg());
        std::fs::write(&path, format!("colour = \"red\"\n{}", to_toml(&cfg()).unwrap())).unwrap();
        let err = load(&path, positive_epochs).unwrap_err().to_string();
        assert!(err.contains("config.toml") && err.contains("colour"), "{err}");
        let missing = dir.path().join("missing.toml");
        let err = load(&missing, positive_epochs).unwrap_err().to_string();
        assert!(err.contains("missing.toml"), "{err}");
    }

    #[test]
    fn deep_nesting_and_huge_documents_are_errors_not_crashes() {
        // 100 000 nested arrays or inline tables: toml's parser refuses deep nesting (a recursion limit), so a
        // hostile config is a named error, never a stack overflow.
        for deep in [
            format!("name = {}{}", "[".repeat(100_000), "]".repeat(100_000)),
            format!("name = {}{}", "{a = ".repeat(100_000), "}".repeat(100_000)),
            format!("[a.{}c]", "b.".repeat(100_000)),
        ] {
            let err = from_toml_str(&deep, Path::new("deep.toml"), positive_epochs).unwrap_err();
            assert!(err.to_string().contains("deep.toml"), "{err}");
        }
        // A dotted override 100 000 keys deep names itself.
        let key = vec!["train"; 100_000].join(".");
        let err = apply(&[format!("{key}=1").as_str()]).unwrap_err();
        assert!(matches!(err, Error::BadOverride { .. }), "{err}");
    }
}
