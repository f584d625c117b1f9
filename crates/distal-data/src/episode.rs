//! The episode records: [`Episode`] (one episode's metadata as read from a
//! v3.0 or v2.1 dataset) with its [`VideoSpan`]s, the episodes' other
//! fields ([`EpisodeFields`]), and the writer's record of a saved episode
//! ([`EpisodeRecord`]).

use std::collections::BTreeMap;
use std::ops::Range;

use serde_json::Value as Json;

use crate::stats::{FeatureStats, MinMaxKind};

/// Where an episode's frames of one video feature are (v3.0: many
/// episodes per mp4; v2.1: one mp4 per episode, `from_timestamp` 0).
#[derive(Clone, Debug, PartialEq)]
pub struct VideoSpan {
    /// `videos/{key}/chunk_index`.
    pub chunk_index: usize,
    /// `videos/{key}/file_index`.
    pub file_index: usize,
    /// `videos/{key}/from_timestamp`, seconds into the file.
    pub from_timestamp: f64,
    /// `videos/{key}/to_timestamp`.
    pub to_timestamp: f64,
}

/// One episode's metadata (a row of `meta/episodes/…parquet`).
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// `episode_index` (equal to its position).
    pub episode_index: usize,
    /// The distinct tasks of its frames.
    pub tasks: Vec<String>,
    /// Number of frames.
    pub length: usize,
    /// `data/chunk_index`.
    pub data_chunk_index: usize,
    /// `data/file_index`.
    pub data_file_index: usize,
    /// Global index of its first frame.
    pub dataset_from_index: usize,
    /// One past the global index of its last frame.
    pub dataset_to_index: usize,
    /// Video locations by feature name (empty for image datasets).
    pub videos: BTreeMap<String, VideoSpan>,
    /// Its `stats/<feature>/<stat>` columns, by feature.
    pub stats: BTreeMap<String, FeatureStats>,
}

impl Episode {
    /// Its global frame range.
    pub fn frames(&self) -> Range<usize> {
        self.dataset_from_index..self.dataset_to_index
    }
}

/// Every episode's metadata fields beyond the ones [`Episode`] models (e.g.
/// a `success` column), by episode.
pub(crate) type EpisodeFields = Vec<serde_json::Map<String, Json>>;

/// What the writer keeps of a saved episode until it writes the episode
/// metadata.
pub(crate) struct EpisodeRecord {
    /// The distinct tasks of its frames, in first-appearance order.
    pub tasks: Vec<String>,
    /// Number of frames.
    pub length: usize,
    /// `data/chunk_index`.
    pub chunk: usize,
    /// `data/file_index`.
    pub file: usize,
    /// Global index of its first frame.
    pub from: usize,
    /// In `info.features` order, features with stats only.
    pub stats: Vec<(String, FeatureStats, MinMaxKind)>,
    /// Per video feature, in the writer's video order.
    pub videos: Vec<VideoSpan>,
}
