//! Token indexes and link checks: every foreign key of the 13 tables is resolved once, at load, into an index.
//!
//! After [`Index::build`] succeeds, every `usize` stored here is a valid position in its table, so the reader never
//! looks a token up again and never fails on a dangling link. The reverse indexes mirror the devkit's
//! `__make_reverse_index__`: keyframe sample_data per channel of each sample, annotations of each sample, the
//! map of each log.

use std::collections::HashMap;
use std::path::{Component, Path};

use calico_geometry::frames::try_isometry_from_wxyz;

use crate::error::{Error, Result};
use crate::limits::check_translation;
use crate::nuscenes::tables::Tables;

/// Resolved links of one `sample_data` record.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SdLinks {
    /// → sample.
    pub sample: usize,
    /// → ego_pose.
    pub ego_pose: usize,
    /// → calibrated_sensor.
    pub calib: usize,
    /// → sensor (through calibrated_sensor).
    pub sensor: usize,
    /// → sample_data, previous of the same sensor.
    pub prev: Option<usize>,
}

/// Resolved links of one `sample_annotation` record.
#[derive(Debug, Clone)]
pub(crate) struct AnnLinks {
    /// → sample.
    pub sample: usize,
    /// → category (through instance).
    pub category: usize,
    /// → attribute, at most one.
    pub attribute: Option<usize>,
    /// → visibility.
    pub visibility: Option<usize>,
    /// → sample_annotation.
    pub prev: Option<usize>,
    /// → sample_annotation.
    pub next: Option<usize>,
}

/// All token indexes of one dataset.
#[derive(Debug, Default)]
pub(crate) struct Index {
    pub sample: HashMap<String, usize>,
    pub sample_data: HashMap<String, usize>,
    pub scene_by_name: HashMap<String, usize>,
    pub sd: Vec<SdLinks>,
    pub ann: Vec<AnnLinks>,
    /// Scene of each sample.
    pub sample_scene: Vec<usize>,
    /// Keyframe sample_data of each sample, as (sensor, sample_data) pairs.
    pub sample_keyframes: Vec<Vec<(usize, usize)>>,
    /// Annotations of each sample, in table order.
    pub sample_anns: Vec<Vec<usize>>,
    /// Samples of each scene, in chain order (`first_sample_token` → `next`).
    pub scene_samples: Vec<Vec<usize>>,
    /// Log of each scene.
    pub scene_log: Vec<usize>,
    /// Sensor index by channel name.
    pub sensor_by_channel: HashMap<String, usize>,
}

type TokenMap = HashMap<String, usize>;

fn token_map<T>(table: &'static str, records: &[T], token: impl Fn(&T) -> &str) -> Result<TokenMap> {
    let mut map = HashMap::with_capacity(records.len());
    for (i, r) in records.iter().enumerate() {
        if map.insert(token(r).to_string(), i).is_some() {
            return Err(Error::DuplicateToken {
                table,
                token: token(r).to_string(),
            });
        }
    }
    Ok(map)
}

/// A foreign-key resolver for one (table, field) pair.
struct Link<'a> {
    map: &'a TokenMap,
    table: &'static str,
    field: &'static str,
    target: &'static str,
}

impl Link<'_> {
    fn get(&self, token: &str) -> Result<usize> {
        self.map.get(token).copied().ok_or_else(|| Error::DanglingToken {
            table: self.table,
            field: self.field,
            token: token.to_string(),
            target: self.target,
        })
    }

    /// `""` is a null link.
    fn get_opt(&self, token: &str) -> Result<Option<usize>> {
        if token.is_empty() {
            Ok(None)
        } else {
            self.get(token).map(Some)
        }
    }
}

fn link<'a>(map: &'a TokenMap, table: &'static str, field: &'static str, target: &'static str) -> Link<'a> {
    Link {
        map,
        table,
        field,
        target,
    }
}

/// Whether a dataset-relative `filename` stays inside the root: relative, no `..`, not empty.
pub(crate) fn is_contained(filename: &str) -> bool {
    let path = Path::new(filename);
    !filename.is_empty()
        && path
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir))
        && !filename.contains('\\')
}

fn check_filename(table: &'static str, token: &str, filename: &str, root: &Path) -> Result<()> {
    if is_contained(filename) {
        Ok(())
    } else {
        Err(Error::PathEscapesRoot {
            table,
            token: token.to_string(),
            filename: filename.to_string(),
            root: root.to_path_buf(),
        })
    }
}

fn check_pose(table: &'static str, token: &str, translation: [f64; 3], rotation: [f64; 4]) -> Result<()> {
    let bad = |reason: String| Error::BadRecord {
        table,
        token: token.to_string(),
        reason,
    };
    try_isometry_from_wxyz(translation, rotation).map_err(|e| bad(e.to_string()))?;
    check_translation(&translation).map_err(bad)
}

impl Index {
    /// Builds every index and checks every link, pose and filename of `t` (`root` only names the errors).
    pub fn build(t: &Tables, root: &Path) -> Result<Index> {
        let m_scene = token_map("scene", &t.scene, |r| &r.token)?;
        let m_sample = token_map("sample", &t.sample, |r| &r.token)?;
        let m_sd = token_map("sample_data", &t.sample_data, |r| &r.token)?;
        let m_ep = token_map("ego_pose", &t.ego_pose, |r| &r.token)?;
        let m_cs = token_map("calibrated_sensor", &t.calibrated_sensor, |r| &r.token)?;
        let m_sensor = token_map("sensor", &t.sensor, |r| &r.token)?;
        let m_ann = token_map("sample_annotation", &t.sample_annotation, |r| &r.token)?;
        let m_inst = token_map("instance", &t.instance, |r| &r.token)?;
        let m_cat = token_map("category", &t.category, |r| &r.token)?;
        let m_attr = token_map("attribute", &t.attribute, |r| &r.token)?;
        let m_vis = token_map("visibility", &t.visibility, |r| &r.token)?;
        let m_log = token_map("log", &t.log, |r| &r.token)?;
        token_map("map", &t.map, |r| &r.token)?;

        let mut idx = Index {
            sample: m_sample.clone(),
            sample_data: m_sd.clone(),
            ..Index::default()
        };
        check_small_tables(t, &m_log, &m_sensor, &m_cat, &m_ann, root)?;
        idx.sensor_by_channel = t
            .sensor
            .iter()
            .enumerate()
            .map(|(i, s)| (s.channel.clone(), i))
            .collect();

        let scene_log = link(&m_log, "scene", "log_token", "log");
        idx.scene_log = t
            .scene
            .iter()
            .map(|s| scene_log.get(&s.log_token))
            .collect::<Result<_>>()?;
        for (i, s) in t.scene.iter().enumerate() {
            if idx.scene_by_name.insert(s.name.clone(), i).is_some() {
                return Err(bad(
                    "scene",
                    &s.token,
                    format!("scene name {} appears twice", s.name),
                ));
            }
        }

        let l_scene = link(&m_scene, "sample", "scene_token", "scene");
        let l_prev = link(&m_sample, "sample", "prev", "sample");
        let l_next = link(&m_sample, "sample", "next", "sample");
        for s in &t.sample {
            idx.sample_scene.push(l_scene.get(&s.scene_token)?);
            l_prev.get_opt(&s.prev)?;
            l_next.get_opt(&s.next)?;
        }
        idx.build_sample_data(t, &m_sample, &m_ep, &m_cs, root)?;
        idx.build_annotations(t, &m_sample, &m_ann, &m_inst, &m_attr, &m_vis)?;
        idx.build_scene_chains(t, &m_sample)?;
        Ok(idx)
    }

    fn build_sample_data(
        &mut self,
        t: &Tables,
        m_sample: &TokenMap,
        m_ep: &TokenMap,
        m_cs: &TokenMap,
        root: &Path,
    ) -> Result<()> {
        for ep in &t.ego_pose {
            check_pose("ego_pose", &ep.token, ep.translation, ep.rotation)?;
        }
        let m_sd = &self.sample_data;
        let (l_sample, l_ep) = (
            link(m_sample, "sample_data", "sample_token", "sample"),
            link(m_ep, "sample_data", "ego_pose_token", "ego_pose"),
        );
        let l_cs = link(
            m_cs,
            "sample_data",
            "calibrated_sensor_token",
            "calibrated_sensor",
        );
        let (l_prev, l_next) = (
            link(m_sd, "sample_data", "prev", "sample_data"),
            link(m_sd, "sample_data", "next", "sample_data"),
        );
        let mut cs_sensor = Vec::with_capacity(t.calibrated_sensor.len());
        let m_sensor = token_map("sensor", &t.sensor, |r| &r.token)?;
        let l_sensor = link(&m_sensor, "calibrated_sensor", "sensor_token", "sensor");
        for cs in &t.calibrated_sensor {
            cs_sensor.push(l_sensor.get(&cs.sensor_token)?);
        }
        self.sample_keyframes = vec![Vec::new(); t.sample.len()];
        let mut sd_links = Vec::with_capacity(t.sample_data.len());
        for (i, sd) in t.sample_data.iter().enumerate() {
            check_filename("sample_data", &sd.token, &sd.filename, root)?;
            let calib = l_cs.get(&sd.calibrated_sensor_token)?;
            let links = SdLinks {
                sample: l_sample.get(&sd.sample_token)?,
                ego_pose: l_ep.get(&sd.ego_pose_token)?,
                calib,
                sensor: cs_sensor[calib],
                prev: l_prev.get_opt(&sd.prev)?,
            };
            l_next.get_opt(&sd.next)?;
            if sd.is_key_frame {
                let keyframes = &mut self.sample_keyframes[links.sample];
                if keyframes.iter().any(|&(sensor, _)| sensor == links.sensor) {
                    let channel = &t.sensor[links.sensor].channel;
                    return Err(bad(
                        "sample_data",
                        &sd.token,
                        format!("second keyframe of {channel} in its sample"),
                    ));
                }
                keyframes.push((links.sensor, i));
            }
            sd_links.push(links);
        }
        self.sd = sd_links;
        Ok(())
    }

    fn build_annotations(
        &mut self,
        t: &Tables,
        m_sample: &TokenMap,
        m_ann: &TokenMap,
        m_inst: &TokenMap,
        m_attr: &TokenMap,
        m_vis: &TokenMap,
    ) -> Result<()> {
        const T: &str = "sample_annotation";
        let l_sample = link(m_sample, T, "sample_token", "sample");
        let l_inst = link(m_inst, T, "instance_token", "instance");
        let l_attr = link(m_attr, T, "attribute_tokens", "attribute");
        let l_vis = link(m_vis, T, "visibility_token", "visibility");
        let (l_prev, l_next) = (link(m_ann, T, "prev", T), link(m_ann, T, "next", T));
        let m_cat = token_map("category", &t.category, |r| &r.token)?;
        let l_cat = link(&m_cat, "instance", "category_token", "category");
        let inst_cat = t
            .instance
            .iter()
            .map(|i| l_cat.get(&i.category_token))
            .collect::<Result<Vec<_>>>()?;
        self.sample_anns = vec![Vec::new(); t.sample.len()];
        for (i, a) in t.sample_annotation.iter().enumerate() {
            check_pose(T, &a.token, a.translation, a.rotation)?;
            if a.size.iter().any(|s| !s.is_finite() || *s < 0.0) {
                return Err(bad(
                    T,
                    &a.token,
                    format!("size {:?} is not finite and non-negative", a.size),
                ));
            }
            if a.attribute_tokens.len() > 1 {
                return Err(bad(
                    T,
                    &a.token,
                    "more than one attribute (the devkit refuses this too)".into(),
                ));
            }
            let attribute = a
                .attribute_tokens
                .first()
                .map(|tok| l_attr.get(tok))
                .transpose()?;
            let links = AnnLinks {
                sample: l_sample.get(&a.sample_token)?,
                category: inst_cat[l_inst.get(&a.instance_token)?],
                attribute,
                visibility: l_vis.get_opt(&a.visibility_token)?,
                prev: l_prev.get_opt(&a.prev)?,
                next: l_next.get_opt(&a.next)?,
            };
            self.sample_anns[links.sample].push(i);
            self.ann.push(links);
        }
        Ok(())
    }

    fn build_scene_chains(&mut self, t: &Tables, m_sample: &TokenMap) -> Result<()> {
        for (si, scene) in t.scene.iter().enumerate() {
            let first =
                link(m_sample, "scene", "first_sample_token", "sample").get(&scene.first_sample_token)?;
            link(m_sample, "scene", "last_sample_token", "sample").get(&scene.last_sample_token)?;
            let mut chain = Vec::new();
            let mut cur = Some(first);
            while let Some(s) = cur {
                if chain.len() >= t.sample.len() || self.sample_scene[s] != si {
                    let reason = "sample chain leaves the scene or loops".to_string();
                    return Err(bad("scene", &scene.token, reason));
                }
                chain.push(s);
                cur = m_sample.get(&t.sample[s].next).copied();
            }
            if chain.last().map(|&s| t.sample[s].token.as_str()) != Some(scene.last_sample_token.as_str()) {
                return Err(bad(
                    "scene",
                    &scene.token,
                    "sample chain does not end at last_sample_token".into(),
                ));
            }
            self.scene_samples.push(chain);
        }
        Ok(())
    }
}

fn check_small_tables(
    t: &Tables,
    m_log: &TokenMap,
    m_sensor: &TokenMap,
    m_cat: &TokenMap,
    m_ann: &TokenMap,
    root: &Path,
) -> Result<()> {
    for m in &t.map {
        check_filename("map", &m.token, &m.filename, root)?;
        let l = link(m_log, "map", "log_tokens", "log");
        for tok in &m.log_tokens {
            l.get(tok)?;
        }
    }
    for cs in &t.calibrated_sensor {
        link(m_sensor, "calibrated_sensor", "sensor_token", "sensor").get(&cs.sensor_token)?;
        check_pose("calibrated_sensor", &cs.token, cs.translation, cs.rotation)?;
        let k = &cs.camera_intrinsic;
        if !(k.is_empty() || (k.len() == 3 && k.iter().all(|row| row.len() == 3))) {
            return Err(bad(
                "calibrated_sensor",
                &cs.token,
                "camera_intrinsic is neither [] nor 3x3".into(),
            ));
        }
    }
    for inst in &t.instance {
        link(m_cat, "instance", "category_token", "category").get(&inst.category_token)?;
        link(m_ann, "instance", "first_annotation_token", "sample_annotation")
            .get(&inst.first_annotation_token)?;
        link(m_ann, "instance", "last_annotation_token", "sample_annotation")
            .get(&inst.last_annotation_token)?;
    }
    Ok(())
}

fn bad(table: &'static str, token: &str, reason: String) -> Error {
    Error::BadRecord {
        table,
        token: token.to_string(),
        reason,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn containment_of_filenames() {
        assert!(is_contained("samples/LIDAR_TOP/a.pcd.bin"));
        assert!(is_contained("./samples/a.jpg"));
        assert!(!is_contained("../secret"));
        assert!(!is_contained("samples/../../x"));
        assert!(!is_contained("/etc/passwd"));
        assert!(!is_contained(""));
        assert!(!is_contained("samples\\..\\x"));
    }
}
