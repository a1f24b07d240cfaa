//! Articulated objects: links made of meshes, joints between them, the markers stuck on them.
//!
//! Every link's geometry is authored in the *base* frame with all joints at state 0 (closed). A
//! joint moves its child link relative to its parent by a screw motion about (revolute) or along
//! (prismatic) an axis given in the parent's frame at rest, so `parent_from_child(0)` is the
//! identity. This keeps the model open to triangle meshes from other sources (a
//! PartNet-Mobility `mobility.urdf` with OBJ parts maps onto it link by link).

use std::fmt;
use std::str::FromStr;
use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::mesh::Mesh;

/// The categories the virtual lab can build.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Category {
    /// Countertop microwave: one revolute door.
    Microwave,
    /// Fridge: door (sometimes with a door-in-door panel) and a freezer drawer.
    Fridge,
    /// Chest of one to three drawers.
    DrawerCabinet,
    /// Dishwasher: a drop-down door, then a rack that can only move once the door is open.
    Dishwasher,
    /// Laptop: a lid on a hinge.
    Laptop,
    /// Front-loading washing machine: round door and a detergent drawer.
    WashingMachine,
    /// Pedal bin with a hinged lid.
    TrashCan,
    /// Storage box with a hinged lid.
    Box,
    /// Cupboard with doors above and drawers below.
    StorageFurniture,
    /// Toilet: lid and seat on one hinge; the seat lifts only after the lid.
    Toilet,
    /// Wall window with a sliding sash.
    SlidingWindow,
}

impl Category {
    /// Every category.
    pub const ALL: [Category; 11] = [
        Category::Microwave,
        Category::Fridge,
        Category::DrawerCabinet,
        Category::Dishwasher,
        Category::Laptop,
        Category::WashingMachine,
        Category::TrashCan,
        Category::Box,
        Category::StorageFurniture,
        Category::Toilet,
        Category::SlidingWindow,
    ];

    /// The name used on the command line and in files (`drawer_cabinet`).
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Category::Microwave => "microwave",
            Category::Fridge => "fridge",
            Category::DrawerCabinet => "drawer_cabinet",
            Category::Dishwasher => "dishwasher",
            Category::Laptop => "laptop",
            Category::WashingMachine => "washing_machine",
            Category::TrashCan => "trash_can",
            Category::Box => "box",
            Category::StorageFurniture => "storage_furniture",
            Category::Toilet => "toilet",
            Category::SlidingWindow => "sliding_window",
        }
    }
}

impl fmt::Display for Category {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Category {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let wanted = s.trim().to_ascii_lowercase().replace('-', "_");
        Category::ALL
            .into_iter()
            .find(|c| c.name() == wanted)
            .ok_or_else(|| {
                format!(
                    "unknown category {s:?}; expected one of: {}",
                    Category::ALL.map(Category::name).join(", ")
                )
            })
    }
}

/// Revolute or prismatic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JointKind {
    /// Rotation about the axis; state in radians, right-hand rule.
    Revolute,
    /// Translation along the axis; state in metres.
    Prismatic,
}

/// A precondition of operating a joint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Requirement {
    /// The joint that must be open.
    pub joint: usize,
    /// How far, as a fraction of its range.
    pub min_fraction: f64,
}

/// A surface where a marker can be stuck (link frame at rest).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StickerFace {
    /// Centre of the usable area.
    pub center: Point3<f64>,
    /// Unit "right" direction on the face as a person reads a sticker on it.
    pub right: Vector3<f64>,
    /// Unit "up" direction on the face.
    pub up: Vector3<f64>,
    /// Half extent along `right` (metres).
    pub half_right: f64,
    /// Half extent along `up`.
    pub half_up: f64,
    /// Relative preference when choosing faces.
    pub weight: f64,
}

impl StickerFace {
    /// The outward normal (`right × up`).
    #[must_use]
    pub fn normal(&self) -> Vector3<f64> {
        self.right.cross(&self.up)
    }
}

/// One rigid part.
#[derive(Debug, Clone)]
pub struct Link {
    /// Name (`base`, `door`, `drawer_1`, …).
    pub name: String,
    /// Geometry, base frame at rest.
    pub meshes: Vec<Arc<Mesh>>,
    /// Where staff may stick markers.
    pub sticker_faces: Vec<StickerFace>,
}

/// A joint between two links.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Joint {
    /// Name (`door_hinge`, …).
    pub name: String,
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// Parent link index.
    pub parent: usize,
    /// Child link index.
    pub child: usize,
    /// Unit axis in the parent frame at rest; positive states open the joint.
    pub axis: Unit<Vector3<f64>>,
    /// A point on the axis (parent frame at rest); for prismatic joints the handle's rest point.
    pub anchor: Point3<f64>,
    /// Lowest state (closed is 0).
    pub lower: f64,
    /// Highest state (fully open).
    pub upper: f64,
    /// Joint that must be open before this one can move.
    pub requires: Option<Requirement>,
    /// Where the hand grasps it (child frame at rest).
    pub handle: Point3<f64>,
    /// Outward direction of the handle's face (child frame at rest): the hand comes from there.
    pub handle_normal: Vector3<f64>,
}

impl Joint {
    /// `parent_from_child` at state `q`.
    #[must_use]
    pub fn motion(&self, q: f64) -> Isometry3<f64> {
        match self.kind {
            JointKind::Revolute => {
                let r = UnitQuaternion::from_axis_angle(&self.axis, q);
                let a = self.anchor.coords;
                Isometry3::from_parts(Translation3::from(a - r * a), r)
            }
            JointKind::Prismatic => Isometry3::from_parts(
                Translation3::from(self.axis.into_inner() * q),
                UnitQuaternion::identity(),
            ),
        }
    }
}

/// A marker stuck on a link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MarkerPlacement {
    /// Id in the object's dictionary.
    pub id: u32,
    /// Link index.
    pub link: usize,
    /// Side of the black border, metres.
    pub side_m: f64,
    /// The marker frame (OpenCV's: x right, y up, z out of the face) in the link frame at rest.
    pub link_from_marker: Isometry3<f64>,
}

/// What the object stands on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Support {
    /// The floor.
    Floor,
    /// A table whose top is at `height_m`.
    Table {
        /// Height of the table top.
        height_m: f64,
    },
    /// Set into a wall whose face is the base frame's `y = 0` plane.
    Wall,
}

/// A procedural or loaded articulated object.
#[derive(Debug, Clone)]
pub struct ArticulatedObject {
    /// Category.
    pub category: Category,
    /// Instance id (stable for one object seed).
    pub instance: String,
    /// Links; index 0 is the base.
    pub links: Vec<Link>,
    /// Joints in parent-before-child order.
    pub joints: Vec<Joint>,
    /// Markers.
    pub markers: Vec<MarkerPlacement>,
    /// Overall size `(width, depth, height)` in metres (base frame axes).
    pub size_m: [f64; 3],
    /// What it stands on.
    pub support: Support,
    /// Base frame in the world.
    pub world_from_base: Isometry3<f64>,
}

impl ArticulatedObject {
    /// The object id written to metadata and file names: `dishwasher-0007`.
    #[must_use]
    pub fn object_id(&self) -> String {
        format!("{}-{}", self.category, self.instance)
    }

    /// `world_from_link` of every link for joint states `q` (one per joint).
    #[must_use]
    pub fn link_poses(&self, q: &[f64]) -> Vec<Isometry3<f64>> {
        let mut poses = vec![self.world_from_base; self.links.len()];
        for (j, joint) in self.joints.iter().enumerate() {
            poses[joint.child] = poses[joint.parent] * joint.motion(q[j]);
        }
        poses
    }

    /// Checks the structure: joint order, indices, ranges, requirements.
    pub fn validate(&self) -> Result<(), String> {
        if self.links.is_empty() {
            return Err("an object needs at least its base link".into());
        }
        let mut placed = vec![false; self.links.len()];
        placed[0] = true;
        for (j, joint) in self.joints.iter().enumerate() {
            if joint.parent >= self.links.len() || joint.child >= self.links.len() {
                return Err(format!(
                    "joint {:?} names a link that does not exist",
                    joint.name
                ));
            }
            if !placed[joint.parent] {
                return Err(format!(
                    "joint {:?} comes before the joint that moves its parent",
                    joint.name
                ));
            }
            if placed[joint.child] {
                return Err(format!(
                    "link {} has two parents",
                    self.links[joint.child].name
                ));
            }
            placed[joint.child] = true;
            if !(joint.lower <= 0.0 && joint.upper > joint.lower) {
                return Err(format!(
                    "joint {:?} has range [{}, {}]; closed (0) must be inside it",
                    joint.name, joint.lower, joint.upper
                ));
            }
            if let Some(r) = joint.requires
                && r.joint >= j
            {
                return Err(format!(
                    "joint {:?} requires a joint that is not before it",
                    joint.name
                ));
            }
        }
        if let Some(i) = placed.iter().position(|p| !p) {
            return Err(format!("link {} is not attached", self.links[i].name));
        }
        let mut ids: Vec<u32> = self.markers.iter().map(|m| m.id).collect();
        ids.sort_unstable();
        if ids.windows(2).any(|w| w[0] == w[1]) {
            return Err("two markers share an id".into());
        }
        Ok(())
    }

    /// The joint that moves a link, if any.
    #[must_use]
    pub fn joint_of_link(&self, link: usize) -> Option<usize> {
        self.joints.iter().position(|j| j.child == link)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn revolute_motion_turns_about_the_anchor() {
        let joint = Joint {
            name: "door".into(),
            kind: JointKind::Revolute,
            parent: 0,
            child: 1,
            axis: Vector3::z_axis(),
            anchor: Point3::new(1.0, 0.0, 0.0),
            lower: 0.0,
            upper: 2.0,
            requires: None,
            handle: Point3::origin(),
            handle_normal: Vector3::y(),
        };
        let m = joint.motion(std::f64::consts::FRAC_PI_2);
        // The anchor stays; a point 1 m from it along x turns onto y.
        assert!((m * Point3::new(1.0, 0.0, 0.5) - Point3::new(1.0, 0.0, 0.5)).norm() < 1e-12);
        assert!((m * Point3::new(2.0, 0.0, 0.0) - Point3::new(1.0, 1.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn category_names_parse_back() {
        for c in Category::ALL {
            assert_eq!(c.name().parse::<Category>().unwrap(), c);
        }
        let err = "spaceship".parse::<Category>().unwrap_err();
        assert!(err.contains("microwave"), "{err}");
    }
}
