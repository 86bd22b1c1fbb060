//! [`NuScenesSplit`]: the keyframes of a split (or a label-fraction subset of it) as a [`SceneDataset`].

use std::collections::HashSet;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::nuscenes::reader::NuScenes;
use crate::nuscenes::splits::Split;
use crate::sample::{LoadOptions, Sample, SceneDataset};

/// The keyframes of some scenes of a [`NuScenes`] dataset, loaded with fixed [`LoadOptions`].
///
/// Scenes are kept in the dataset's `scene` table order and samples in chain order within each scene, so
/// index `i` always names the same keyframe.
#[derive(Debug, Clone)]
pub struct NuScenesSplit {
    nusc: Arc<NuScenes>,
    name: String,
    scenes: Vec<usize>,
    samples: Vec<usize>,
    options: LoadOptions,
}

impl NuScenesSplit {
    /// The scenes of `split` that are in the dataset (names of the list that the dataset lacks are skipped, as
    /// the devkit's eval does).
    pub fn new(nusc: Arc<NuScenes>, split: &Split, options: LoadOptions) -> Result<NuScenesSplit> {
        let names: HashSet<String> = split
            .scene_names(nusc.root(), nusc.version())?
            .into_iter()
            .collect();
        let scenes: Vec<usize> = (0..nusc.tables().scene.len())
            .filter(|&s| names.contains(&nusc.tables().scene[s].name))
            .collect();
        Self::from_scenes(nusc, split.name().to_string(), scenes, options)
    }

    /// Every scene of the dataset.
    pub fn all(nusc: Arc<NuScenes>, options: LoadOptions) -> Result<NuScenesSplit> {
        let scenes = (0..nusc.tables().scene.len()).collect();
        Self::from_scenes(nusc, "all".to_string(), scenes, options)
    }

    fn from_scenes(
        nusc: Arc<NuScenes>,
        name: String,
        scenes: Vec<usize>,
        options: LoadOptions,
    ) -> Result<NuScenesSplit> {
        if options.sweeps == 0 {
            return Err(Error::InvalidArgument(
                "LoadOptions.sweeps must be at least 1".into(),
            ));
        }
        let samples = scenes
            .iter()
            .flat_map(|&s| nusc.scene_samples(s).iter().copied())
            .collect();
        Ok(NuScenesSplit {
            nusc,
            name,
            scenes,
            samples,
            options,
        })
    }

    /// The label-fraction subset used for fine-tuning with fewer labels: every k-th scene of this split
    /// (k = round(1 / fraction), starting with the first), e.g. 0.05 keeps scenes 0, 20, 40, ...
    pub fn label_fraction(&self, fraction: f64) -> Result<NuScenesSplit> {
        if !(fraction > 0.0 && fraction <= 1.0) {
            return Err(Error::InvalidArgument(format!(
                "label fraction {fraction} is not in (0, 1]"
            )));
        }
        let k = (1.0 / fraction).round().max(1.0) as usize;
        let scenes = self.scenes.iter().copied().step_by(k).collect();
        let name = format!("{}@{fraction}", self.name);
        Self::from_scenes(self.nusc.clone(), name, scenes, self.options.clone())
    }

    /// The same keyframes loaded with other options.
    pub fn with_options(&self, options: LoadOptions) -> Result<NuScenesSplit> {
        Self::from_scenes(self.nusc.clone(), self.name.clone(), self.scenes.clone(), options)
    }

    /// Name of the split (`mini_val`, `train@0.05`, ...).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The scenes (indexes into the `scene` table).
    pub fn scenes(&self) -> &[usize] {
        &self.scenes
    }

    /// The keyframes (indexes into the `sample` table), in dataset order.
    pub fn sample_indices(&self) -> &[usize] {
        &self.samples
    }

    /// The sample token of keyframe `index`.
    pub fn token(&self, index: usize) -> Result<&str> {
        let s = self.sample_at(index)?;
        Ok(&self.nusc.tables().sample[s].token)
    }

    /// The underlying dataset.
    pub fn nuscenes(&self) -> &Arc<NuScenes> {
        &self.nusc
    }

    /// The load options.
    pub fn options(&self) -> &LoadOptions {
        &self.options
    }

    fn sample_at(&self, index: usize) -> Result<usize> {
        self.samples.get(index).copied().ok_or(Error::IndexOutOfRange {
            index,
            len: self.samples.len(),
        })
    }
}

impl SceneDataset for NuScenesSplit {
    fn len(&self) -> usize {
        self.samples.len()
    }

    fn get(&self, index: usize) -> Result<Sample> {
        self.nusc.load(self.sample_at(index)?, &self.options)
    }
}
