//! The room around the object, the demonstrator's hand and forearm, and the assembly of a frame's
//! scene for the renderer.

use std::collections::HashMap;
use std::sync::Arc;

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::mesh::{Material, Mesh};
use crate::motion::{HandSegment, MotionScript, Profile};
use crate::object::{ArticulatedObject, Support};
use crate::render::{LABEL_ENVIRONMENT, LABEL_HAND, LABEL_LINK0, SceneItem};

/// Static meshes of the room, placed in the world.
#[derive(Debug, Clone, Default)]
pub struct Environment {
    /// Meshes and where they are.
    pub parts: Vec<(Arc<Mesh>, Isometry3<f64>)>,
}

impl Environment {
    /// A floor, a wall behind the object, a table if it stands on one, a wall with an opening
    /// if it is set into one.
    pub fn around(object: &ArticulatedObject, rng: &mut ChaCha8Rng) -> Self {
        let floor_colour = match rng.random_range(0..3) {
            0 => [0.45, 0.42, 0.38],
            1 => [0.3, 0.3, 0.32],
            _ => [0.6, 0.5, 0.36],
        };
        let wall_colour = [
            rng.random_range(0.6..0.85),
            rng.random_range(0.6..0.85),
            rng.random_range(0.55..0.8),
        ];
        let [w, d, _h] = object.size_m;
        let mut parts = Vec::new();
        let identity = Isometry3::identity();
        parts.push((
            Arc::new(Mesh::rectangle(
                -12.0,
                12.0,
                -12.0,
                12.0,
                true,
                Material::diffuse(floor_colour),
            )),
            identity,
        ));
        let base = object.world_from_base.translation.vector;
        match object.support {
            Support::Wall => {
                // The wall face is the base frame's y = 0 plane; leave the window's opening.
                let opening_x = w / 2.0;
                let sill = object
                    .links
                    .first()
                    .and_then(|l| {
                        l.meshes
                            .iter()
                            .filter_map(|m| m.bounds())
                            .map(|b| f64::from(b.0.z))
                            .reduce(f64::min)
                    })
                    .unwrap_or(0.8);
                let top = object.size_m[2];
                let wall = Material::diffuse(wall_colour);
                for (x0, x1, z0, z1) in [
                    (-12.0, -opening_x, 0.0, 4.0),
                    (opening_x, 12.0, 0.0, 4.0),
                    (-opening_x, opening_x, 0.0, sill),
                    (-opening_x, opening_x, top, 4.0),
                ] {
                    parts.push((
                        Arc::new(vertical_wall(x0, x1, z0, z1, wall.clone())),
                        Isometry3::translation(base.x, base.y, base.z),
                    ));
                }
                // Outdoors: a far facade beyond the depth camera's range.
                parts.push((
                    Arc::new(vertical_wall(
                        -20.0,
                        20.0,
                        0.0,
                        15.0,
                        Material::diffuse([0.5, 0.6, 0.7]),
                    )),
                    Isometry3::translation(base.x, base.y + 12.0, base.z),
                ));
            }
            Support::Floor | Support::Table { .. } => {
                let gap = rng.random_range(0.02..0.5);
                let wall_y = base.y + d / 2.0 + gap;
                parts.push((
                    Arc::new(vertical_wall(
                        -12.0,
                        12.0,
                        0.0,
                        4.0,
                        Material::diffuse(wall_colour),
                    )),
                    Isometry3::translation(0.0, wall_y, 0.0),
                ));
                if let Support::Table { height_m } = object.support {
                    let wood = Material::diffuse([
                        rng.random_range(0.35..0.7),
                        rng.random_range(0.25..0.5),
                        rng.random_range(0.15..0.35),
                    ]);
                    let tw = w + rng.random_range(0.3..0.9);
                    let td = d + rng.random_range(0.15..0.4);
                    let ty1 = wall_y - 0.01;
                    let ty0 = ty1 - td;
                    let tx = rng.random_range(-0.15..0.15);
                    let top = Mesh::cuboid(
                        Point3::new(tx, (ty0 + ty1) / 2.0, height_m - 0.015),
                        Vector3::new(tw, td, 0.03),
                        wood.clone(),
                    );
                    parts.push((Arc::new(top), identity));
                    for (lx, ly) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                        let leg = Mesh::cuboid(
                            Point3::new(
                                tx + lx * (tw / 2.0 - 0.04),
                                (ty0 + ty1) / 2.0 + ly * (td / 2.0 - 0.04),
                                (height_m - 0.03) / 2.0,
                            ),
                            Vector3::new(0.05, 0.05, height_m - 0.03),
                            wood.clone(),
                        );
                        parts.push((Arc::new(leg), identity));
                    }
                }
            }
        }
        // Side walls a few metres away, so no camera looks out of the room.
        let side = Material::diffuse(wall_colour.map(|c| c * 0.9));
        for sign in [-1.0f64, 1.0] {
            let x = sign * rng.random_range(3.0..5.0);
            // The wall faces −y; turn it to face the room (−x on the right, +x on the left).
            let rotation = UnitQuaternion::from_axis_angle(
                &Vector3::z_axis(),
                -sign * std::f64::consts::FRAC_PI_2,
            );
            parts.push((
                Arc::new(vertical_wall(-12.0, 12.0, 0.0, 4.0, side.clone())),
                Isometry3::from_parts(Translation3::new(x, 0.0, 0.0), rotation),
            ));
        }
        Self { parts }
    }
}

impl Environment {
    /// A room with nothing in it but a floor and a far wall (board takes).
    pub fn empty_room(rng: &mut ChaCha8Rng) -> Self {
        let grey = rng.random_range(0.35..0.7);
        Self {
            parts: vec![
                (
                    Arc::new(Mesh::rectangle(
                        -12.0,
                        12.0,
                        -12.0,
                        12.0,
                        true,
                        Material::diffuse([grey * 0.8, grey * 0.75, grey * 0.7]),
                    )),
                    Isometry3::identity(),
                ),
                (
                    Arc::new(vertical_wall(
                        -12.0,
                        12.0,
                        0.0,
                        4.0,
                        Material::diffuse([grey, grey, grey * 0.95]),
                    )),
                    Isometry3::translation(0.0, 2.5, 0.0),
                ),
            ],
        }
    }

    /// Appends the room's items for the renderer.
    pub fn push_items<'a>(&'a self, out: &mut Vec<SceneItem<'a>>) {
        for (mesh, pose) in &self.parts {
            out.push(SceneItem {
                mesh,
                world_from_local: *pose,
                label: LABEL_ENVIRONMENT,
            });
        }
    }
}

/// A wall in the plane `y = 0` spanning `[x0, x1] × [z0, z1]`, facing −y.
fn vertical_wall(x0: f64, x1: f64, z0: f64, z1: f64, material: Material) -> Mesh {
    // Local rectangle in z = 0 facing +z; rotate local +z onto world −y, local y onto world z.
    let rect = Mesh::rectangle(x0, x1, z0, z1, true, material.clone());
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[
        Vector3::x(),
        Vector3::z(),
        -Vector3::y(),
    ]));
    let mut out = Mesh::new(material);
    out.append(
        &rect,
        &Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_rotation_matrix(&rotation),
        ),
    );
    out
}

/// The demonstrator's hand and forearm.
#[derive(Debug, Clone)]
pub struct HandModel {
    /// Meshes in the hand frame: origin at the grasp point, z towards the elbow, x across the
    /// back of the hand.
    pub meshes: Vec<Arc<Mesh>>,
    /// Where the shoulder is (world).
    pub shoulder: Point3<f64>,
    /// Where the hand rests between demonstrations (world).
    pub rest: Point3<f64>,
}

impl HandModel {
    /// A random hand and sleeve for an operator standing in front of `object`.
    pub fn random(object: &ArticulatedObject, rng: &mut ChaCha8Rng) -> Self {
        let skin = [
            [0.75, 0.55, 0.45],
            [0.55, 0.38, 0.28],
            [0.35, 0.24, 0.18],
            [0.85, 0.68, 0.58],
        ][rng.random_range(0..4)];
        let sleeve = [
            rng.random_range(0.05..0.7),
            rng.random_range(0.05..0.7),
            rng.random_range(0.05..0.7),
        ];
        let skin_m = Material::diffuse(skin);
        let scale = rng.random_range(0.92..1.08);
        let meshes = vec![
            // Palm and back of the hand.
            Arc::new(Mesh::cuboid(
                Point3::new(0.0, 0.0, 0.06 * scale),
                Vector3::new(0.085, 0.03, 0.1) * scale,
                skin_m.clone(),
            )),
            // Fingers curled round the handle.
            Arc::new(Mesh::cuboid(
                Point3::new(0.0, -0.012, -0.005),
                Vector3::new(0.08, 0.05, 0.035) * scale,
                skin_m.clone(),
            )),
            // Thumb.
            Arc::new(Mesh::cuboid(
                Point3::new(0.05 * scale, 0.0, 0.03),
                Vector3::new(0.025, 0.025, 0.06) * scale,
                skin_m.clone(),
            )),
            // Wrist and forearm in a sleeve from a little above the wrist.
            Arc::new({
                let mut m = Mesh::new(skin_m.clone());
                m.append(
                    &Mesh::cylinder(0.027 * scale, 0.03 * scale, 0.08, 10, skin_m),
                    &Isometry3::translation(0.0, 0.0, 0.1 * scale),
                );
                m
            }),
            Arc::new({
                let sleeve_m = Material::diffuse(sleeve);
                let mut m = Mesh::new(sleeve_m.clone());
                m.append(
                    &Mesh::cylinder(0.04 * scale, 0.05 * scale, 0.22, 12, sleeve_m),
                    &Isometry3::translation(0.0, 0.0, 0.17 * scale),
                );
                m
            }),
        ];
        let [_, d, h] = object.size_m;
        let base = object.world_from_base;
        let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let front = base * Point3::new(0.0, -d / 2.0, 0.0);
        let top = base.translation.vector.z + h;
        let shoulder_z = rng.random_range(1.3f64..1.48).min(top + 0.6).max(0.9);
        let shoulder = Point3::new(
            front.x + side * rng.random_range(0.15..0.35),
            front.y - rng.random_range(0.4..0.55),
            shoulder_z,
        );
        let rest = Point3::new(shoulder.x + side * 0.2, shoulder.y - 0.1, shoulder.z - 0.7);
        Self {
            meshes,
            shoulder,
            rest,
        }
    }

    /// The hand pose grasping a handle at `grasp` whose face points along `normal` (world).
    #[must_use]
    pub fn grasp_pose(&self, grasp: &Point3<f64>, normal: &Vector3<f64>) -> Isometry3<f64> {
        let n = normal.normalize();
        let mut arm = (self.shoulder - grasp).normalize();
        // The forearm comes from in front of the face, never through it.
        let along = arm.dot(&n);
        if along < 0.35 {
            arm = (arm + n * (0.35 - along)).normalize();
        }
        self.frame(&(grasp + n * 0.015), &arm, &n)
    }

    /// The hand pose holding the handle of `object`'s `joint`, the links at `world_from_link`.
    #[must_use]
    pub fn holding(
        &self,
        object: &ArticulatedObject,
        world_from_link: &[Isometry3<f64>],
        joint: usize,
    ) -> Isometry3<f64> {
        let j = &object.joints[joint];
        let pose = world_from_link[j.child];
        self.grasp_pose(&(pose * j.handle), &(pose * j.handle_normal))
    }

    /// The hand pose at rest, forearm hanging down.
    #[must_use]
    pub fn rest_pose(&self) -> Isometry3<f64> {
        let arm = (self.shoulder - self.rest).normalize();
        self.frame(&self.rest, &arm, &-Vector3::y())
    }

    fn frame(
        &self,
        origin: &Point3<f64>,
        arm: &Vector3<f64>,
        facing: &Vector3<f64>,
    ) -> Isometry3<f64> {
        let z = *arm;
        let mut x = facing.cross(&z);
        if x.norm() < 1e-6 {
            x = Vector3::z().cross(&z);
        }
        let x = x.normalize();
        let y = z.cross(&x);
        let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
        Isometry3::from_parts(
            Translation3::from(origin.coords),
            UnitQuaternion::from_rotation_matrix(&r),
        )
    }
}

/// Everything needed to assemble the scene at any time of a take.
#[derive(Debug, Clone)]
pub struct SceneModel {
    /// The object (with its markers).
    pub object: ArticulatedObject,
    /// The room.
    pub environment: Environment,
    /// The hand, when the take has one.
    pub hand: Option<HandModel>,
    /// Sticker meshes by marker id (marker frame).
    pub stickers: HashMap<u32, Arc<Mesh>>,
}

/// The scene's moving state at one instant.
#[derive(Debug, Clone)]
pub struct SceneState {
    /// Joint states.
    pub joint_states: Vec<f64>,
    /// `world_from_link` of every link.
    pub world_from_link: Vec<Isometry3<f64>>,
    /// Hand pose, when the hand is in the scene.
    pub world_from_hand: Option<Isometry3<f64>>,
}

impl SceneModel {
    /// The state at `t_s` of a scripted demonstration.
    #[must_use]
    pub fn state_at(&self, script: &MotionScript, t_s: f64) -> SceneState {
        let q = script.states_at(t_s);
        let poses = self.object.link_poses(&q);
        let world_from_hand = self.hand.as_ref().and_then(|hand| {
            let grasp_of = |joint: usize| hand.holding(&self.object, &poses, joint);
            match *script.hand_at(t_s)? {
                HandSegment::Away { .. } => None,
                HandSegment::Hold { joint, .. } => Some(grasp_of(joint)),
                HandSegment::Reach {
                    start_s,
                    end_s,
                    from_joint,
                    to_joint,
                } => {
                    let a = from_joint.map_or_else(|| hand.rest_pose(), grasp_of);
                    let b = to_joint.map_or_else(|| hand.rest_pose(), grasp_of);
                    let s = Profile::MinimumJerk
                        .progress((t_s - start_s) / (end_s - start_s).max(1e-6));
                    Some(a.lerp_slerp(&b, s))
                }
            }
        });
        SceneState {
            joint_states: q,
            world_from_link: poses,
            world_from_hand,
        }
    }

    /// World poses of every marker (in the order of `object.markers`).
    #[must_use]
    pub fn marker_poses(&self, state: &SceneState) -> Vec<Isometry3<f64>> {
        self.object
            .markers
            .iter()
            .map(|m| state.world_from_link[m.link] * m.link_from_marker)
            .collect()
    }

    /// The renderer's items for a state.
    pub fn items<'a>(&'a self, state: &SceneState, out: &mut Vec<SceneItem<'a>>) {
        out.clear();
        self.environment.push_items(out);
        for (i, link) in self.object.links.iter().enumerate() {
            for mesh in &link.meshes {
                out.push(SceneItem {
                    mesh,
                    world_from_local: state.world_from_link[i],
                    label: LABEL_LINK0 + i as u16,
                });
            }
        }
        for m in &self.object.markers {
            if let Some(mesh) = self.stickers.get(&m.id) {
                out.push(SceneItem {
                    mesh,
                    world_from_local: state.world_from_link[m.link] * m.link_from_marker,
                    label: LABEL_LINK0 + m.link as u16,
                });
            }
        }
        if let (Some(hand), Some(pose)) = (&self.hand, state.world_from_hand) {
            for mesh in &hand.meshes {
                out.push(SceneItem {
                    mesh,
                    world_from_local: pose,
                    label: LABEL_HAND,
                });
            }
        }
    }
}
