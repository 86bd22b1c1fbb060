//! TensorBoard event files of a run folder, both *derived* files, so that a run resumed after a kill ends
//! with the content of an uninterrupted one (wall times aside):
//!
//! ```text
//! <run>/events.out.tfevents.calico.steps    one event per metrics.jsonl line, rebuilt from it whenever the
//!                                           log is opened (a resume truncates it first), then appended to
//! <run>/events.out.tfevents.calico.outputs  the run's pictures and evaluation metrics, rewritten atomically
//!                                           whenever they are
//! ```
//!
//! TensorBoard loads every file whose name holds `tfevents`, so `tensorboard --logdir runs/` shows each run
//! folder (each pre-training stage, each fine-tune, each cell of a table) as one run.

use std::path::Path;

use calico_tensorboard::{Event, EventLog, Image, unix_time_s, write_events_file};
use serde_json::Value;

use crate::error::Result;
use crate::run::MetricsLog;

/// The step events of a run folder (rebuilt from `metrics.jsonl`).
pub const STEP_EVENTS: &str = "events.out.tfevents.calico.steps";

/// The output events of a run folder (pictures, evaluation metrics).
pub const OUTPUT_EVENTS: &str = "events.out.tfevents.calico.outputs";

/// The fields of a `metrics.jsonl` line logged under `train/` (the loss is `loss/total`; every other number,
/// the terms of a composite loss, is `loss/<name>`; `step`, `total_steps` and `unix_time_s` are the event's
/// own).
const TRAIN_FIELDS: [&str; 7] = [
    "epoch",
    "lr",
    "grad_norm",
    "frames_per_s",
    "data_wait_s",
    "step_s",
    "comm_s",
];

/// The TensorBoard tag of a numeric field of a `metrics.jsonl` line, `None` for the event's own fields.
pub fn step_tag(field: &str) -> Option<String> {
    match field {
        "step" | "total_steps" | "unix_time_s" => None,
        "loss" => Some("loss/total".to_string()),
        f if TRAIN_FIELDS.contains(&f) => Some(format!("train/{f}")),
        f => Some(format!("loss/{f}")),
    }
}

/// The event of one `metrics.jsonl` line: its numeric fields as scalars ([`step_tag`]) at its `step`, at
/// its `unix_time_s`. `None` for a line without a step.
pub fn step_event(line: &Value) -> Option<Event> {
    let step = line.get("step")?.as_u64()?;
    let wall_time = line.get("unix_time_s").and_then(Value::as_f64).unwrap_or(0.0);
    let values: Vec<(String, f32)> = line
        .as_object()?
        .iter()
        .filter_map(|(k, v)| Some((step_tag(k)?, v.as_f64()? as f32)))
        .collect();
    Some(Event::scalars(
        step,
        wall_time,
        values.iter().map(|(t, v)| (t.as_str(), *v)),
    ))
}

/// Rewrites `<dir>/`[`STEP_EVENTS`] atomically from the lines of the metrics log `metrics` (none when it
/// does not exist) and opens it for appending.
pub(crate) fn rebuild_step_events(dir: &Path, metrics: &Path) -> Result<EventLog> {
    let lines = match metrics.exists() {
        true => MetricsLog::read_all(metrics)?,
        false => Vec::new(),
    };
    let events: Vec<Event> = lines.iter().filter_map(step_event).collect();
    let first = events.first().map_or_else(unix_time_s, |e| e.wall_time);
    let path = dir.join(STEP_EVENTS);
    write_events_file(&path, first, &events)?;
    Ok(EventLog::append_to(&path)?)
}

/// The numbers of a JSON document as `(tag, value)` scalars: `prefix/key` for a number, `prefix/key/sub`
/// inside an object (arrays, strings and nulls are left out), in document order.
pub fn json_scalars(prefix: &str, value: &Value) -> Vec<(String, f64)> {
    let mut out = Vec::new();
    collect_numbers(prefix, value, &mut out);
    out
}

fn collect_numbers(tag: &str, value: &Value, out: &mut Vec<(String, f64)>) {
    match value {
        Value::Number(n) => out.extend(n.as_f64().map(|v| (tag.to_string(), v))),
        Value::Object(map) => {
            for (k, v) in map {
                collect_numbers(&format!("{tag}/{k}"), v, out);
            }
        }
        _ => {}
    }
}

/// Rewrites `<dir>/`[`OUTPUT_EVENTS`] atomically: `scalars` as one event at `step`, then the PNG pictures
/// `<dir>/<name>.png` of `pictures` (those that exist), each tagged with its name, at `step`.
pub fn write_output_events(
    dir: &Path,
    step: u64,
    scalars: &[(String, f64)],
    pictures: &[&str],
) -> Result<()> {
    let now = unix_time_s();
    let mut events = Vec::new();
    if !scalars.is_empty() {
        events.push(Event::scalars(
            step,
            now,
            scalars.iter().map(|(t, v)| (t.as_str(), *v as f32)),
        ));
    }
    for name in pictures {
        let path = dir.join(format!("{name}.png"));
        if path.is_file() {
            events.push(Event::image(step, now, name, Image::from_png_file(&path)?));
        }
    }
    Ok(write_events_file(&dir.join(OUTPUT_EVENTS), now, &events)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_metrics_line_becomes_tagged_scalars_at_its_step_and_time() {
        let line = serde_json::json!({"step": 3, "total_steps": 9, "epoch": 0, "loss": 0.5, "lr": 1e-3,
            "grad_norm": 2.0, "frames_per_s": 8.0, "unix_time_s": 1.5e9, "stage": "prc", "plrc": 0.25});
        let event = step_event(&line).unwrap();
        assert_eq!((event.step, event.wall_time), (3, 1.5e9));
        let mut tags: Vec<(String, f32)> = event
            .summary
            .unwrap()
            .value
            .into_iter()
            .map(|v| (v.tag, v.simple_value.unwrap()))
            .collect();
        tags.sort_by(|a, b| a.0.cmp(&b.0));
        let want = [
            ("loss/plrc", 0.25),
            ("loss/total", 0.5),
            ("train/epoch", 0.0),
            ("train/frames_per_s", 8.0),
            ("train/grad_norm", 2.0),
            ("train/lr", 1e-3),
        ];
        assert_eq!(tags, want.map(|(t, v)| (t.to_string(), v)));
        assert!(step_event(&serde_json::json!({"loss": 1.0})).is_none());
    }

    #[test]
    fn nested_numbers_are_tagged_by_their_path() {
        let doc = serde_json::json!({"NDS": 0.5, "tp_errors": {"mATE": 1.0}, "per_class": [1, 2], "x": null});
        let mut got = json_scalars("eval", &doc);
        got.sort_by(|a, b| a.0.cmp(&b.0));
        assert_eq!(
            got,
            [
                ("eval/NDS".to_string(), 0.5),
                ("eval/tp_errors/mATE".to_string(), 1.0)
            ]
        );
    }
}
