//! Settings of packing: the crop and the sampling.

use serde::{Deserialize, Serialize};

/// How a depth frame is cropped to the object (see the crate docs, *Crop*).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CropOptions {
    /// Margin around the object's region, metres.
    pub margin_m: f64,
    /// Readings nearer than this are dropped, metres.
    pub min_depth_m: f64,
    /// Readings at or beyond this are dropped (the official loader drops z ≥ 5 m), metres.
    pub max_depth_m: f64,
    /// Largest distance of a point from a room plane to count as on it, metres.
    pub plane_distance_m: f64,
    /// Points within this of a room plane's far side are removed with it, metres.
    pub plane_keep_above_m: f64,
    /// Room planes searched for at most.
    pub max_planes: usize,
    /// RANSAC iterations per plane.
    pub plane_iterations: usize,
    /// Side of the voxels used for the outlier test and the clustering, metres.
    pub voxel_m: f64,
    /// A point is an isolated outlier when its voxel and the 26 around hold fewer points.
    pub min_neighbours: usize,
    /// Clusters with fewer points than this that touch no seed are dropped.
    pub min_cluster_points: usize,
    /// Object extent used where the object description has no `size_m`, metres.
    pub default_extent_m: f64,
    /// Side of the square cells in which a room plane's surface is told from what stands on
    /// it or is set into it (the mean distance of a cell's points from the plane), metres.
    pub surface_cell_m: f64,
}

impl Default for CropOptions {
    fn default() -> Self {
        Self {
            margin_m: 0.08,
            min_depth_m: 0.1,
            max_depth_m: 5.0,
            plane_distance_m: 0.015,
            plane_keep_above_m: 0.012,
            max_planes: 4,
            plane_iterations: 300,
            voxel_m: 0.02,
            min_neighbours: 6,
            min_cluster_points: 200,
            default_extent_m: 1.0,
            surface_cell_m: 0.03,
        }
    }
}

/// Settings of `pokenet corpus pack`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PackOptions {
    /// T: frames per clip.
    pub frames: usize,
    /// N: points per frame.
    pub points: usize,
    /// Seed of the point sampling (with the clip id, so each clip draws its own).
    pub seed: u64,
    /// The crop.
    pub crop: CropOptions,
}

impl Default for PackOptions {
    fn default() -> Self {
        Self {
            frames: 12,
            points: 4096,
            seed: 0,
            crop: CropOptions::default(),
        }
    }
}

impl PackOptions {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), crate::CorpusError> {
        if self.frames < 2 {
            return Err(crate::CorpusError::Settings(format!(
                "frames per clip must be at least 2, not {}",
                self.frames
            )));
        }
        if self.points == 0 {
            return Err(crate::CorpusError::Settings(
                "points per frame must be at least 1".into(),
            ));
        }
        let c = &self.crop;
        if !(c.voxel_m > 0.0
            && c.surface_cell_m > 0.0
            && c.plane_distance_m > 0.0
            && c.margin_m >= 0.0
            && c.max_depth_m > c.min_depth_m)
        {
            return Err(crate::CorpusError::Settings(format!(
                "crop settings out of range: {c:?}"
            )));
        }
        Ok(())
    }
}
