//! Procedural generators, one per category: random sizes and proportions per instance.
//!
//! Base frame of every object: origin on the supporting surface under the centre of the
//! footprint, x to the object's right (a viewer's right when facing its front), y from the front
//! to the back, z up. The front face is at `y = −depth/2`.

use std::f64::consts::PI;
use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::mesh::{Material, Mesh};
use crate::object::{
    ArticulatedObject, Category, Joint, JointKind, Link, Requirement, StickerFace, Support,
};

/// Axis-aligned extents `[x0, x1] × [y0, y1] × [z0, z1]` in the base frame.
#[derive(Debug, Clone, Copy)]
struct Aabb {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    z0: f64,
    z1: f64,
}

impl Aabb {
    fn new(x0: f64, x1: f64, y0: f64, y1: f64, z0: f64, z1: f64) -> Self {
        Self {
            x0,
            x1,
            y0,
            y1,
            z0,
            z1,
        }
    }
    fn center(&self) -> Point3<f64> {
        Point3::new(
            (self.x0 + self.x1) / 2.0,
            (self.y0 + self.y1) / 2.0,
            (self.z0 + self.z1) / 2.0,
        )
    }
    fn size(&self) -> Vector3<f64> {
        Vector3::new(self.x1 - self.x0, self.y1 - self.y0, self.z1 - self.z0)
    }
    fn mesh(&self, material: &Material) -> Arc<Mesh> {
        Arc::new(Mesh::cuboid(self.center(), self.size(), material.clone()))
    }
    /// The face at `y = y0` (facing −y, the front).
    fn front_face(&self, weight: f64) -> StickerFace {
        StickerFace {
            center: Point3::new(
                (self.x0 + self.x1) / 2.0,
                self.y0,
                (self.z0 + self.z1) / 2.0,
            ),
            right: Vector3::x(),
            up: Vector3::z(),
            half_right: (self.x1 - self.x0) / 2.0,
            half_up: (self.z1 - self.z0) / 2.0,
            weight,
        }
    }
    /// The face at `z = z1` (facing up); read from the front.
    fn top_face(&self, weight: f64) -> StickerFace {
        StickerFace {
            center: Point3::new(
                (self.x0 + self.x1) / 2.0,
                (self.y0 + self.y1) / 2.0,
                self.z1,
            ),
            right: Vector3::x(),
            up: Vector3::y(),
            half_right: (self.x1 - self.x0) / 2.0,
            half_up: (self.y1 - self.y0) / 2.0,
            weight,
        }
    }
    /// The face at `z = z0` (facing down); read from the front when the part is flipped open.
    fn bottom_face(&self, weight: f64) -> StickerFace {
        StickerFace {
            center: Point3::new(
                (self.x0 + self.x1) / 2.0,
                (self.y0 + self.y1) / 2.0,
                self.z0,
            ),
            right: Vector3::x(),
            up: -Vector3::y(),
            half_right: (self.x1 - self.x0) / 2.0,
            half_up: (self.y1 - self.y0) / 2.0,
            weight,
        }
    }
    /// The face at `x = x0` (facing −x).
    fn left_face(&self, weight: f64) -> StickerFace {
        StickerFace {
            center: Point3::new(
                self.x0,
                (self.y0 + self.y1) / 2.0,
                (self.z0 + self.z1) / 2.0,
            ),
            right: -Vector3::y(),
            up: Vector3::z(),
            half_right: (self.y1 - self.y0) / 2.0,
            half_up: (self.z1 - self.z0) / 2.0,
            weight,
        }
    }
    /// The face at `x = x1` (facing +x).
    fn right_face(&self, weight: f64) -> StickerFace {
        StickerFace {
            center: Point3::new(
                self.x1,
                (self.y0 + self.y1) / 2.0,
                (self.z0 + self.z1) / 2.0,
            ),
            right: Vector3::y(),
            up: Vector3::z(),
            half_right: (self.y1 - self.y0) / 2.0,
            half_up: (self.z1 - self.z0) / 2.0,
            weight,
        }
    }
}

/// The inner side of a door's sticker face: the same rectangle on the door's back, `thickness_m`
/// behind its front, facing the other way (what the cameras see once the door is open).
fn inner_face(front: &StickerFace, thickness_m: f64, weight: f64) -> StickerFace {
    let normal = front.normal();
    StickerFace {
        center: front.center - normal * thickness_m,
        right: -front.right,
        up: front.up,
        half_right: front.half_right,
        half_up: front.half_up,
        weight,
    }
}

/// Colours of one instance.
struct Palette {
    body: Material,
    front: Material,
    interior: Material,
    handle: Material,
}

fn jitter(rng: &mut ChaCha8Rng, c: [f32; 3], amount: f32) -> Material {
    let k = 1.0 + rng.random_range(-amount..amount);
    Material::diffuse(c.map(|v| (v * k).clamp(0.02, 0.95)))
}

fn appliance_palette(rng: &mut ChaCha8Rng) -> Palette {
    let body = match rng.random_range(0..4) {
        0 => [0.78, 0.78, 0.76],
        1 => [0.52, 0.53, 0.55],
        2 => [0.12, 0.12, 0.13],
        _ => [0.65, 0.66, 0.68],
    };
    let front = if rng.random_bool(0.5) {
        body
    } else {
        [0.09, 0.09, 0.1]
    };
    Palette {
        body: jitter(rng, body, 0.06),
        front: jitter(rng, front, 0.06),
        interior: jitter(rng, [0.7, 0.7, 0.7], 0.1),
        handle: jitter(rng, [0.35, 0.35, 0.37], 0.2),
    }
}

fn furniture_palette(rng: &mut ChaCha8Rng) -> Palette {
    let body = match rng.random_range(0..4) {
        0 => [0.55, 0.38, 0.22],
        1 => [0.72, 0.58, 0.4],
        2 => [0.8, 0.8, 0.78],
        _ => [0.3, 0.22, 0.15],
    };
    let front = if rng.random_bool(0.6) {
        body
    } else {
        [0.82, 0.82, 0.8]
    };
    Palette {
        body: jitter(rng, body, 0.08),
        front: jitter(rng, front, 0.08),
        interior: jitter(rng, [0.6, 0.5, 0.38], 0.1),
        handle: jitter(rng, [0.25, 0.25, 0.27], 0.3),
    }
}

fn plastic_palette(rng: &mut ChaCha8Rng) -> Palette {
    let hue = [
        [0.7, 0.12, 0.1],
        [0.12, 0.35, 0.7],
        [0.15, 0.5, 0.2],
        [0.75, 0.75, 0.72],
        [0.2, 0.2, 0.22],
        [0.55, 0.42, 0.28],
    ];
    let body = hue[rng.random_range(0..hue.len())];
    let front = hue[rng.random_range(0..hue.len())];
    Palette {
        body: jitter(rng, body, 0.1),
        front: jitter(rng, front, 0.1),
        interior: jitter(rng, [0.1, 0.1, 0.1], 0.2),
        handle: jitter(rng, [0.2, 0.2, 0.2], 0.2),
    }
}

/// Accumulates links and joints.
struct Builder {
    links: Vec<Link>,
    joints: Vec<Joint>,
}

impl Builder {
    fn new() -> Self {
        Self {
            links: vec![Link {
                name: "base".into(),
                meshes: Vec::new(),
                sticker_faces: Vec::new(),
            }],
            joints: Vec::new(),
        }
    }

    fn add_link(&mut self, name: &str) -> usize {
        self.links.push(Link {
            name: name.into(),
            meshes: Vec::new(),
            sticker_faces: Vec::new(),
        });
        self.links.len() - 1
    }

    fn solid(&mut self, link: usize, b: Aabb, material: &Material) {
        self.links[link].meshes.push(b.mesh(material));
    }

    fn face(&mut self, link: usize, face: StickerFace) {
        if face.half_right > 0.0 && face.half_up > 0.0 {
            self.links[link].sticker_faces.push(face);
        }
    }

    /// A box with one open side, walls of thickness `t`; `open` is `'f'` (front) or `'t'` (top).
    fn carcass(
        &mut self,
        link: usize,
        b: Aabb,
        t: f64,
        open: char,
        outside: &Material,
        inside: &Material,
    ) {
        let Aabb {
            x0,
            x1,
            y0,
            y1,
            z0,
            z1,
        } = b;
        self.solid(link, Aabb::new(x0, x0 + t, y0, y1, z0, z1), outside);
        self.solid(link, Aabb::new(x1 - t, x1, y0, y1, z0, z1), outside);
        self.solid(link, Aabb::new(x0 + t, x1 - t, y1 - t, y1, z0, z1), inside);
        self.solid(
            link,
            Aabb::new(x0 + t, x1 - t, y0, y1 - t, z0, z0 + t),
            inside,
        );
        if open == 'f' {
            self.solid(
                link,
                Aabb::new(x0 + t, x1 - t, y0, y1 - t, z1 - t, z1),
                outside,
            );
        } else {
            self.solid(
                link,
                Aabb::new(x0 + t, x1 - t, y0, y0 + t, z0 + t, z1),
                outside,
            );
        }
    }

    /// An open-topped bin (drawer box, rack) inside `b`.
    fn bin(&mut self, link: usize, b: Aabb, t: f64, material: &Material) {
        let Aabb {
            x0,
            x1,
            y0,
            y1,
            z0,
            z1,
        } = b;
        self.solid(link, Aabb::new(x0, x1, y0, y1, z0, z0 + t), material);
        self.solid(link, Aabb::new(x0, x0 + t, y0, y1, z0, z1), material);
        self.solid(link, Aabb::new(x1 - t, x1, y0, y1, z0, z1), material);
        self.solid(
            link,
            Aabb::new(x0 + t, x1 - t, y1 - t, y1, z0, z1),
            material,
        );
        self.solid(
            link,
            Aabb::new(x0 + t, x1 - t, y0, y0 + t, z0, z1),
            material,
        );
    }

    #[allow(clippy::too_many_arguments)]
    fn joint(
        &mut self,
        name: &str,
        kind: JointKind,
        parent: usize,
        child: usize,
        axis: Vector3<f64>,
        anchor: Point3<f64>,
        upper: f64,
        handle: Point3<f64>,
        handle_normal: Vector3<f64>,
    ) -> usize {
        self.joints.push(Joint {
            name: name.into(),
            kind,
            parent,
            child,
            axis: Unit::new_normalize(axis),
            anchor,
            lower: 0.0,
            upper,
            requires: None,
            handle,
            handle_normal,
        });
        self.joints.len() - 1
    }

    fn finish(
        self,
        category: Category,
        instance: String,
        size_m: [f64; 3],
        support: Support,
    ) -> ArticulatedObject {
        ArticulatedObject {
            category,
            instance,
            links: self.links,
            joints: self.joints,
            markers: Vec::new(),
            size_m,
            support,
            world_from_base: Isometry3::identity(),
        }
    }
}

/// A vertical bar handle on a front face at `y_front`, its grasp point at its middle.
fn vertical_handle(
    b: &mut Builder,
    link: usize,
    x: f64,
    y_front: f64,
    z0: f64,
    z1: f64,
    m: &Material,
) -> Point3<f64> {
    b.solid(
        link,
        Aabb::new(x - 0.012, x + 0.012, y_front - 0.035, y_front, z0, z1),
        m,
    );
    Point3::new(x, y_front - 0.035, (z0 + z1) / 2.0)
}

/// A horizontal bar handle on a front face at `y_front`, its grasp point at its middle.
fn horizontal_handle(
    b: &mut Builder,
    link: usize,
    x0: f64,
    x1: f64,
    y_front: f64,
    z: f64,
    m: &Material,
) -> Point3<f64> {
    b.solid(
        link,
        Aabb::new(x0, x1, y_front - 0.03, y_front, z - 0.011, z + 0.011),
        m,
    );
    Point3::new((x0 + x1) / 2.0, y_front - 0.03, z)
}

fn deg(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    rng.random_range(lo..hi) * PI / 180.0
}

/// Builds a random instance of `category`.
pub fn build(category: Category, rng: &mut ChaCha8Rng, instance: String) -> ArticulatedObject {
    match category {
        Category::Microwave => microwave(rng, instance),
        Category::Fridge => fridge(rng, instance),
        Category::DrawerCabinet => drawer_cabinet(rng, instance),
        Category::Dishwasher => dishwasher(rng, instance),
        Category::Laptop => laptop(rng, instance),
        Category::WashingMachine => washing_machine(rng, instance),
        Category::TrashCan => trash_can(rng, instance),
        Category::Box => storage_box(rng, instance),
        Category::StorageFurniture => storage_furniture(rng, instance),
        Category::Toilet => toilet(rng, instance),
        Category::SlidingWindow => sliding_window(rng, instance),
    }
}

fn microwave(rng: &mut ChaCha8Rng, instance: String) -> ArticulatedObject {
    let p = appliance_palette(rng);
    let w = rng.random_range(0.45..0.6);
    let d = rng.random_range(0.34..0.45);
    let h = rng.random_range(0.27..0.34);
    let panel_w = w * rng.random_range(0.22..0.28);
    let door_t = 0.03;
    let mut b = Builder::new();
    let body = Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, 0.0, h);
    b.carcass(
        0,
        Aabb::new(-w / 2.0, w / 2.0 - panel_w, -d / 2.0, d / 2.0, 0.0, h),
        0.015,
        'f',
        &p.body,
        &p.interior,
    );
    let panel = Aabb::new(w / 2.0 - panel_w, w / 2.0, -d / 2.0, d / 2.0, 0.0, h);
    b.solid(0, panel, &p.body);
    b.face(0, panel.front_face(2.0));
    b.face(0, body.top_face(1.0));
    b.face(0, body.left_face(0.7));
    b.face(0, panel.right_face(0.7));
    let door = b.add_link("door");
    let dx1 = w / 2.0 - panel_w;
    let door_box = Aabb::new(-w / 2.0, dx1, -d / 2.0 - door_t, -d / 2.0, 0.004, h - 0.004);
    b.solid(door, door_box, &p.front);
    let handle = vertical_handle(
        &mut b,
        door,
        dx1 - 0.035,
        -d / 2.0 - door_t,
        0.2 * h,
        0.8 * h,
        &p.handle,
    );
    let mut face = door_box.front_face(1.0);
    face.half_right -= 0.035;
    face.center.x -= 0.035;
    b.face(door, face);
    b.face(door, inner_face(&face, door_t, 1.0));
    b.joint(
        "door_hinge",
        JointKind::Revolute,
        0,
        door,
        -Vector3::z(),
        Point3::new(-w / 2.0, -d / 2.0 - door_t, 0.0),
        deg(rng, 95.0, 125.0),
        handle,
        -Vector3::y(),
    );
    b.finish(
        Category::Microwave,
        instance,
        [w, d, h],
        Support::Table {
            height_m: rng.random_range(0.72..0.92),
        },
    )
}

fn fridge(rng: &mut ChaCha8Rng, instance: String) -> ArticulatedObject {
    let p = appliance_palette(rng);
    let w = rng.random_range(0.55..0.8);
    let d = rng.random_range(0.6..0.75);
    let h = rng.random_range(1.45..1.85);
    let plinth = 0.06;
    let door_t = 0.06;
    let freezer_top = plinth + rng.random_range(0.3..0.45);
    let mut b = Builder::new();
    let body = Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, 0.0, h);
    b.carcass(
        0,
        Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, plinth, h),
        0.04,
        'f',
        &p.body,
        &p.interior,
    );
    b.solid(
        0,
        Aabb::new(
            -w / 2.0 + 0.01,
            w / 2.0 - 0.01,
            -d / 2.0 + 0.03,
            d / 2.0,
            0.0,
            plinth,
        ),
        &p.handle,
    );
    b.solid(
        0,
        Aabb::new(
            -w / 2.0 + 0.04,
            w / 2.0 - 0.04,
            -d / 2.0,
            d / 2.0 - 0.04,
            freezer_top,
            freezer_top + 0.04,
        ),
        &p.interior,
    );
    let shelves = rng.random_range(1..4);
    for i in 0..shelves {
        let z = freezer_top + (h - freezer_top) * f64::from(i + 1) / f64::from(shelves + 1);
        b.solid(
            0,
            Aabb::new(
                -w / 2.0 + 0.04,
                w / 2.0 - 0.04,
                -d / 2.0 + 0.08,
                d / 2.0 - 0.04,
                z,
                z + 0.008,
            ),
            &p.interior,
        );
    }
    b.face(0, body.left_face(1.0));
    b.face(0, body.right_face(1.0));
    b.face(0, body.top_face(0.5));

    // Main door, hinged on a random side.
    let hinge_left = rng.random_bool(0.5);
    let (hinge_x, axis, free_x) = if hinge_left {
        (-w / 2.0, -Vector3::z(), w / 2.0)
    } else {
        (w / 2.0, Vector3::z(), -w / 2.0)
    };
    let inward = if hinge_left { -1.0 } else { 1.0 };
    let door = b.add_link("door");
    let door_box = Aabb::new(
        -w / 2.0,
        w / 2.0,
        -d / 2.0 - door_t,
        -d / 2.0,
        freezer_top + 0.005,
        h,
    );
    b.solid(door, door_box, &p.front);
    // Door bins on the inside.
    b.solid(
        door,
        Aabb::new(
            -w / 2.0 + 0.06,
            w / 2.0 - 0.06,
            -d / 2.0,
            -d / 2.0 + 0.1,
            freezer_top + 0.3,
            freezer_top + 0.33,
        ),
        &p.interior,
    );
    let handle_x = free_x + inward * 0.06;
    let handle = vertical_handle(
        &mut b,
        door,
        handle_x,
        -d / 2.0 - door_t,
        freezer_top + 0.25,
        freezer_top + 0.25 + 0.35,
        &p.handle,
    );
    b.joint(
        "door_hinge",
        JointKind::Revolute,
        0,
        door,
        axis,
        Point3::new(hinge_x, -d / 2.0 - door_t, 0.0),
        deg(rng, 95.0, 125.0),
        handle,
        -Vector3::y(),
    );
    let door_h = h - freezer_top;
    // Door-in-door panel (a real product): hinged on the main door, same side.
    if rng.random_bool(0.3) && door_h > 0.9 {
        let panel = b.add_link("door_in_door");
        let (px0, px1) = if hinge_left {
            (-w / 2.0 + 0.03, w / 2.0 - 0.12)
        } else {
            (-w / 2.0 + 0.12, w / 2.0 - 0.03)
        };
        let pz0 = freezer_top + 0.15 + 0.35;
        let pz1 = h - 0.12;
        let pt = 0.02;
        let panel_box = Aabb::new(
            px0,
            px1,
            -d / 2.0 - door_t - pt,
            -d / 2.0 - door_t,
            pz0,
            pz1,
        );
        b.solid(panel, panel_box, &p.body);
        let (phx, pfree) = if hinge_left { (px0, px1) } else { (px1, px0) };
        let ph = vertical_handle(
            &mut b,
            panel,
            pfree + inward * 0.04,
            -d / 2.0 - door_t - pt,
            pz0 + 0.1,
            pz0 + 0.35,
            &p.handle,
        );
        let mut pf = panel_box.front_face(1.0);
        pf.half_right -= 0.06;
        pf.center.x += if hinge_left { -0.06 } else { 0.06 };
        b.face(panel, pf);
        b.face(panel, inner_face(&pf, pt, 1.0));
        b.joint(
            "door_in_door_hinge",
            JointKind::Revolute,
            door,
            panel,
            axis,
            Point3::new(phx, -d / 2.0 - door_t - pt, 0.0),
            deg(rng, 90.0, 110.0),
            ph,
            -Vector3::y(),
        );
        // The main door keeps the strip below the panel for its own markers.
        b.face(
            door,
            Aabb::new(
                -w / 2.0 + 0.02,
                w / 2.0 - 0.02,
                -d / 2.0 - door_t,
                -d / 2.0,
                freezer_top + 0.02,
                pz0 - 0.02,
            )
            .front_face(1.0),
        );
        b.face(door, inner_face(&door_box.front_face(1.0), door_t, 1.0));
    } else {
        let mut f = door_box.front_face(1.0);
        f.half_right -= 0.09;
        f.center.x -= inward * 0.09;
        b.face(door, f);
        b.face(door, inner_face(&f, door_t, 1.0));
    }

    // Freezer drawer.
    let drawer = b.add_link("freezer_drawer");
    let front = Aabb::new(
        -w / 2.0,
        w / 2.0,
        -d / 2.0 - door_t,
        -d / 2.0,
        plinth + 0.003,
        freezer_top - 0.003,
    );
    b.solid(drawer, front, &p.front);
    b.bin(
        drawer,
        Aabb::new(
            -w / 2.0 + 0.05,
            w / 2.0 - 0.05,
            -d / 2.0,
            -d / 2.0 + 0.75 * d,
            plinth + 0.04,
            freezer_top - 0.05,
        ),
        0.01,
        &p.interior,
    );
    let handle = horizontal_handle(
        &mut b,
        drawer,
        -0.15,
        0.15,
        -d / 2.0 - door_t,
        freezer_top - 0.05,
        &p.handle,
    );
    let mut f = front.front_face(1.0);
    f.half_up -= 0.04;
    f.center.z -= 0.04;
    b.face(drawer, f);
    b.joint(
        "freezer_slide",
        JointKind::Prismatic,
        0,
        drawer,
        -Vector3::y(),
        handle,
        rng.random_range(0.5..0.7) * d,
        handle,
        -Vector3::y(),
    );
    b.finish(
        Category::Fridge,
        instance,
        [w, d + door_t, h],
        Support::Floor,
    )
}

fn drawer_cabinet(rng: &mut ChaCha8Rng, instance: String) -> ArticulatedObject {
    let p = furniture_palette(rng);
    let n = rng.random_range(1..=3);
    let w = rng.random_range(0.4..0.9);
    let d = rng.random_range(0.4..0.6);
    let h = rng.random_range(0.25 + 0.2 * f64::from(n)..0.45 + 0.22 * f64::from(n));
    let plinth = 0.05;
    let top_t = 0.025;
    let front_t = 0.02;
    let mut b = Builder::new();
    let body = Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, 0.0, h);
    b.carcass(
        0,
        Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, plinth, h - top_t),
        0.018,
        'f',
        &p.body,
        &p.interior,
    );
    b.solid(
        0,
        Aabb::new(
            -w / 2.0 - 0.01,
            w / 2.0 + 0.01,
            -d / 2.0 - 0.03,
            d / 2.0,
            h - top_t,
            h,
        ),
        &p.body,
    );
    b.solid(
        0,
        Aabb::new(
            -w / 2.0 + 0.02,
            w / 2.0 - 0.02,
            -d / 2.0 + 0.02,
            d / 2.0,
            0.0,
            plinth,
        ),
        &p.body,
    );
    b.face(
        0,
        Aabb::new(
            -w / 2.0 - 0.01,
            w / 2.0 + 0.01,
            -d / 2.0 - 0.03,
            d / 2.0,
            h - top_t,
            h,
        )
        .top_face(2.0),
    );
    b.face(0, body.left_face(1.0));
    b.face(0, body.right_face(1.0));
    let zone = (h - top_t - plinth) / f64::from(n);
    for i in 0..n {
        let z0 = plinth + zone * f64::from(i);
        let z1 = z0 + zone;
        if i > 0 {
            b.solid(
                0,
                Aabb::new(
                    -w / 2.0 + 0.018,
                    w / 2.0 - 0.018,
                    -d / 2.0,
                    d / 2.0 - 0.018,
                    z0 - 0.008,
                    z0 + 0.008,
                ),
                &p.body,
            );
        }
        let name = format!("drawer_{}", n - i);
        let link = b.add_link(&name);
        let front = Aabb::new(
            -w / 2.0 + 0.004,
            w / 2.0 - 0.004,
            -d / 2.0 - front_t,
            -d / 2.0,
            z0 + 0.003,
            z1 - 0.003,
        );
        b.solid(link, front, &p.front);
        b.bin(
            link,
            Aabb::new(
                -w / 2.0 + 0.03,
                w / 2.0 - 0.03,
                -d / 2.0,
                d / 2.0 - 0.05,
                z0 + 0.02,
                z1 - 0.03,
            ),
            0.012,
            &p.interior,
        );
        let hz = z1 - 0.3 * zone.min(0.25);
        let hw = (w * 0.15).clamp(0.05, 0.1);
        let handle = horizontal_handle(&mut b, link, -hw, hw, -d / 2.0 - front_t, hz, &p.handle);
        // Stickers left and right of the handle.
        let side_w = (w / 2.0 - hw - 0.02) / 2.0;
        for s in [-1.0, 1.0] {
            b.face(
                link,
                StickerFace {
                    center: Point3::new(
                        s * (hw + 0.01 + side_w),
                        -d / 2.0 - front_t,
                        (z0 + z1) / 2.0,
                    ),
                    right: Vector3::x(),
                    up: Vector3::z(),
                    half_right: side_w,
                    half_up: zone / 2.0 - 0.01,
                    weight: 1.0,
                },
            );
        }
        b.joint(
            &format!("{name}_slide"),
            JointKind::Prismatic,
            0,
            link,
            -Vector3::y(),
            handle,
            rng.random_range(0.6..0.8) * d,
            handle,
            -Vector3::y(),
        );
    }
    b.finish(
        Category::DrawerCabinet,
        instance,
        [w + 0.02, d + 0.03, h],
        Support::Floor,
    )
}

fn dishwasher(rng: &mut ChaCha8Rng, instance: String) -> ArticulatedObject {
    let p = appliance_palette(rng);
    let w = rng.random_range(0.55..0.62);
    let d = rng.random_range(0.55..0.62);
    let h = rng.random_range(0.8..0.87);
    let kick = 0.08;
    let door_t = 0.05;
    let mut b = Builder::new();
    let body = Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, 0.0, h);
    b.carcass(
        0,
        Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, kick, h),
        0.02,
        'f',
        &p.body,
        &p.interior,
    );
    b.solid(
        0,
        Aabb::new(-w / 2.0, w / 2.0, -d / 2.0 + 0.02, d / 2.0, 0.0, kick),
        &p.handle,
    );
    b.face(0, body.top_face(1.5));
    b.face(0, body.left_face(1.0));
    b.face(0, body.right_face(1.0));
    let door = b.add_link("door");
    let door_box = Aabb::new(
        -w / 2.0,
        w / 2.0,
        -d / 2.0 - door_t,
        -d / 2.0,
        kick,
        h - 0.005,
    );
    b.solid(door, door_box, &p.front);
    // The inner liner of the door, seen when it is open.
    let liner = Aabb::new(
        -w / 2.0 + 0.03,
        w / 2.0 - 0.03,
        -d / 2.0,
        -d / 2.0 + 0.01,
        kick + 0.03,
        h - 0.06,
    );
    b.solid(door, liner, &p.interior);
    let handle = horizontal_handle(
        &mut b,
        door,
        -0.18,
        0.18,
        -d / 2.0 - door_t,
        h - 0.05,
        &p.handle,
    );
    let mut f = door_box.front_face(1.0);
    f.half_up -= 0.06;
    f.center.z -= 0.06;
    b.face(door, f);
    // Staff stick the door's inner markers on the liner, seen from above when the door is down.
    b.face(door, inner_face(&liner.front_face(1.0), 0.01, 1.0));
    let door_joint = b.joint(
        "door_hinge",
        JointKind::Revolute,
        0,
        door,
        Vector3::x(),
        Point3::new(0.0, -d / 2.0 - door_t, kick),
        deg(rng, 82.0, 90.0),
        handle,
        -Vector3::y(),
    );
    let rack = b.add_link("lower_rack");
    let rz0 = kick + 0.07;
    let rz1 = rz0 + rng.random_range(0.16..0.22);
    let rack_box = Aabb::new(
        -w / 2.0 + 0.04,
        w / 2.0 - 0.04,
        -d / 2.0 + 0.03,
        d / 2.0 - 0.05,
        rz0,
        rz1,
    );
    b.bin(rack, rack_box, 0.008, &jitter(rng, [0.62, 0.62, 0.64], 0.1));
    let front_wall = Aabb::new(
        rack_box.x0,
        rack_box.x1,
        rack_box.y0,
        rack_box.y0 + 0.008,
        rz0,
        rz1,
    );
    b.face(rack, front_wall.front_face(1.0));
    let handle = Point3::new(0.0, rack_box.y0, rz1);
    let rack_joint = b.joint(
        "lower_rack_slide",
        JointKind::Prismatic,
        0,
        rack,
        -Vector3::y(),
        handle,
        rng.random_range(0.55..0.75) * d,
        handle,
        -Vector3::y(),
    );
    b.joints[rack_joint].requires = Some(Requirement {
        joint: door_joint,
        min_fraction: 0.9,
    });
    b.finish(
        Category::Dishwasher,
        instance,
        [w, d + door_t, h],
        Support::Floor,
    )
}

fn laptop(rng: &mut ChaCha8Rng, instance: String) -> ArticulatedObject {
    let p = plastic_palette(rng);
    let w = rng.random_range(0.3..0.38);
    let d = rng.random_range(0.21..0.26);
    let tb = rng.random_range(0.016..0.022);
    let tl = rng.random_range(0.006..0.009);
    let mut b = Builder::new();
    let base = Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, 0.0, tb);
    b.solid(0, base, &p.body);
    b.solid(
        0,
        Aabb::new(
            -w / 2.0 + 0.02,
            w / 2.0 - 0.02,
            -d / 2.0 + 0.09,
            d / 2.0 - 0.02,
            tb,
            tb + 0.0005,
        ),
        &p.interior,
    );
    // Marker flags taped to the front corners: the base's top is hidden while the lid is shut.
    let flag = 0.075;
    for (x0, x1) in [(-w / 2.0, -w / 2.0 + flag), (w / 2.0 - flag, w / 2.0)] {
        let plate = Aabb::new(x0, x1, -d / 2.0 - 0.004, -d / 2.0 - 0.001, 0.0, flag);
        b.solid(0, plate, &Material::diffuse([0.85, 0.85, 0.82]));
        b.face(0, plate.front_face(1.0));
    }
    b.face(
        0,
        Aabb::new(
            -w / 2.0 + 0.02,
            w / 2.0 - 0.02,
            -d / 2.0 + 0.005,
            -d / 2.0 + 0.085,
            0.0,
            tb,
        )
        .top_face(0.5),
    );
    let lid = b.add_link("lid");
    let lid_box = Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, tb, tb + tl);
    b.solid(lid, lid_box, &p.front);
    b.solid(
        lid,
        Aabb::new(
            -w / 2.0 + 0.015,
            w / 2.0 - 0.015,
            -d / 2.0 + 0.015,
            d / 2.0 - 0.02,
            tb - 0.0005,
            tb,
        ),
        &Material::diffuse([0.03, 0.03, 0.04]),
    );
    b.face(lid, lid_box.top_face(1.0));
    // The screen bezel is thin; stickers go on the screen itself (users do this for tracking).
    let mut screen = lid_box.bottom_face(1.0);
    screen.center.z = tb - 0.0005;
    b.face(lid, screen);
    let handle = Point3::new(0.0, -d / 2.0, tb + tl / 2.0);
    b.joint(
        "lid_hinge",
        JointKind::Revolute,
        0,
        lid,
        -Vector3::x(),
        Point3::new(0.0, d / 2.0, tb),
        deg(rng, 95.0, 130.0),
        handle,
        -Vector3::y(),
    );
    b.finish(
        Category::Laptop,
        instance,
        [w, d + 0.004, tb + tl],
        Support::Table {
            height_m: rng.random_range(0.72..0.8),
        },
    )
}

fn washing_machine(rng: &mut ChaCha8Rng, instance: String) -> ArticulatedObject {
    let p = appliance_palette(rng);
    let w = rng.random_range(0.58..0.62);
    let d = rng.random_range(0.5..0.62);
    let h = rng.random_range(0.82..0.88);
    let mut b = Builder::new();
    let body = Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, 0.0, h);
    b.solid(
        0,
        Aabb::new(-w / 2.0, w / 2.0, -d / 2.0 + 0.3, d / 2.0, 0.0, h),
        &p.body,
    );
    b.solid(
        0,
        Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, -d / 2.0 + 0.3, 0.0, h - 0.14),
        &p.body,
    );
    b.solid(
        0,
        Aabb::new(
            -w / 2.0 + 0.24,
            w / 2.0,
            -d / 2.0,
            -d / 2.0 + 0.3,
            h - 0.14,
            h,
        ),
        &p.body,
    );
    b.solid(
        0,
        Aabb::new(
            -w / 2.0,
            -w / 2.0 + 0.24,
            -d / 2.0,
            -d / 2.0 + 0.3,
            h - 0.02,
            h,
        ),
        &p.body,
    );
    b.face(
        0,
        Aabb::new(
            -w / 2.0 + 0.26,
            w / 2.0 - 0.02,
            -d / 2.0,
            d / 2.0,
            h - 0.135,
            h - 0.005,
        )
        .front_face(2.0),
    );
    b.face(0, body.top_face(1.0));
    b.face(0, body.left_face(0.7));
    b.face(0, body.right_face(0.7));
    let r = rng.random_range(0.19..0.23);
    let zc = (h - 0.14) / 2.0 + 0.03;
    let door = b.add_link("door");
    let door_t = 0.06;
    // A round door: a short cylinder whose axis points out of the front.
    let to_front = Isometry3::from_parts(
        Translation3::new(0.0, -d / 2.0, zc),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI / 2.0),
    );
    let mut ring = Mesh::new(p.front.clone());
    ring.append(
        &Mesh::cylinder(r, r * 0.95, door_t, 24, p.front.clone()),
        &to_front,
    );
    b.links[door].meshes.push(Arc::new(ring));
    let mut porthole = Mesh::new(Material::diffuse([0.06, 0.07, 0.08]));
    porthole.append(
        &Mesh::cylinder(
            r * 0.6,
            r * 0.6,
            0.001,
            24,
            Material::diffuse([0.06, 0.07, 0.08]),
        ),
        &(to_front * Isometry3::translation(0.0, 0.0, door_t)),
    );
    b.links[door].meshes.push(Arc::new(porthole));
    // Stickers on the ring, left and right of the porthole.
    let cap_r = r * 0.95;
    for s in [-1.0, 1.0] {
        let face = StickerFace {
            center: Point3::new(s * (cap_r + r * 0.6) / 2.0, -d / 2.0 - door_t, zc),
            right: Vector3::x(),
            up: Vector3::z(),
            half_right: (cap_r - r * 0.6) / 2.0 - 0.004,
            half_up: r * 0.5,
            weight: 1.0,
        };
        b.face(door, face);
        b.face(door, inner_face(&face, door_t, 1.0));
    }
    let handle = Point3::new(cap_r - 0.03, -d / 2.0 - door_t, zc);
    b.joint(
        "door_hinge",
        JointKind::Revolute,
        0,
        door,
        -Vector3::z(),
        Point3::new(-r, -d / 2.0 - door_t, 0.0),
        deg(rng, 90.0, 120.0),
        handle,
        -Vector3::y(),
    );
    let drawer = b.add_link("detergent_drawer");
    let front = Aabb::new(
        -w / 2.0 + 0.01,
        -w / 2.0 + 0.23,
        -d / 2.0 - 0.015,
        -d / 2.0,
        h - 0.13,
        h - 0.025,
    );
    b.solid(drawer, front, &p.front);
    b.bin(
        drawer,
        Aabb::new(
            front.x0 + 0.005,
            front.x1 - 0.005,
            -d / 2.0,
            -d / 2.0 + 0.28,
            front.z0 + 0.005,
            front.z1 - 0.01,
        ),
        0.006,
        &p.interior,
    );
    b.face(drawer, front.front_face(1.0));
    // The tray's sides just behind the front: inside the machine while it is shut, in view
    // once it slides out, where the hand pulling the front can hide all of the front from both
    // cameras.
    let sides = Aabb::new(
        front.x0 + 0.005,
        front.x1 - 0.005,
        -d / 2.0,
        -d / 2.0 + 0.12,
        front.z0 + 0.005,
        front.z1 - 0.01,
    );
    b.face(drawer, sides.left_face(0.5));
    b.face(drawer, sides.right_face(0.5));
    let handle = Point3::new(
        (front.x0 + front.x1) / 2.0,
        -d / 2.0 - 0.015,
        front.z0 + 0.01,
    );
    b.joint(
        "detergent_slide",
        JointKind::Prismatic,
        0,
        drawer,
        -Vector3::y(),
        handle,
        rng.random_range(0.13..0.2),
        handle,
        -Vector3::y(),
    );
    b.finish(
        Category::WashingMachine,
        instance,
        [w, d + door_t, h],
        Support::Floor,
    )
}

/// A body open at the top with a lid hinged at its back edge (trash can, storage box).
fn lidded(
    rng: &mut ChaCha8Rng,
    category: Category,
    instance: String,
    p: &Palette,
    w: f64,
    d: f64,
    h: f64,
    support: Support,
    max_open_deg: f64,
) -> ArticulatedObject {
    let t = 0.012;
    let lid_t = rng.random_range(0.015..0.03);
    let mut b = Builder::new();
    let body = Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, 0.0, h);
    b.carcass(0, body, t, 't', &p.body, &p.interior);
    b.face(0, body.front_face(2.0));
    b.face(0, body.left_face(1.0));
    b.face(0, body.right_face(1.0));
    let lid = b.add_link("lid");
    let lid_box = Aabb::new(
        -w / 2.0 - 0.005,
        w / 2.0 + 0.005,
        -d / 2.0 - 0.01,
        d / 2.0,
        h,
        h + lid_t,
    );
    b.solid(lid, lid_box, &p.front);
    b.solid(
        lid,
        Aabb::new(
            -0.05,
            0.05,
            -d / 2.0 - 0.035,
            -d / 2.0 - 0.01,
            h + lid_t - 0.012,
            h + lid_t,
        ),
        &p.handle,
    );
    b.face(lid, lid_box.top_face(1.0));
    b.face(lid, lid_box.bottom_face(0.6));
    let handle = Point3::new(0.0, -d / 2.0 - 0.035, h + lid_t - 0.006);
    b.joint(
        "lid_hinge",
        JointKind::Revolute,
        0,
        lid,
        -Vector3::x(),
        Point3::new(0.0, d / 2.0, h),
        deg(rng, 60.0, max_open_deg),
        handle,
        -Vector3::y(),
    );
    b.finish(
        category,
        instance,
        [w + 0.01, d + 0.035, h + lid_t],
        support,
    )
}

fn trash_can(rng: &mut ChaCha8Rng, instance: String) -> ArticulatedObject {
    let p = plastic_palette(rng);
    let w = rng.random_range(0.25..0.36);
    let d = rng.random_range(0.25..0.36);
    let h = rng.random_range(0.4..0.7);
    lidded(
        rng,
        Category::TrashCan,
        instance,
        &p,
        w,
        d,
        h,
        Support::Floor,
        95.0,
    )
}

fn storage_box(rng: &mut ChaCha8Rng, instance: String) -> ArticulatedObject {
    let p = if rng.random_bool(0.5) {
        Palette {
            body: jitter(rng, [0.55, 0.42, 0.28], 0.08),
            front: jitter(rng, [0.55, 0.42, 0.28], 0.08),
            interior: jitter(rng, [0.45, 0.33, 0.2], 0.08),
            handle: jitter(rng, [0.4, 0.3, 0.2], 0.1),
        }
    } else {
        plastic_palette(rng)
    };
    let w = rng.random_range(0.3..0.5);
    let d = rng.random_range(0.25..0.4);
    let h = rng.random_range(0.18..0.35);
    let support = if rng.random_bool(0.5) {
        Support::Table {
            height_m: rng.random_range(0.7..0.9),
        }
    } else {
        Support::Floor
    };
    lidded(rng, Category::Box, instance, &p, w, d, h, support, 140.0)
}

fn storage_furniture(rng: &mut ChaCha8Rng, instance: String) -> ArticulatedObject {
    let p = furniture_palette(rng);
    let w = rng.random_range(0.6..1.2);
    let d = rng.random_range(0.35..0.55);
    let h = rng.random_range(0.8..1.7);
    let plinth = 0.06;
    let top_t = 0.025;
    let front_t = 0.02;
    let mut b = Builder::new();
    let body = Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, 0.0, h);
    b.carcass(
        0,
        Aabb::new(-w / 2.0, w / 2.0, -d / 2.0, d / 2.0, plinth, h - top_t),
        0.018,
        'f',
        &p.body,
        &p.interior,
    );
    let top = Aabb::new(
        -w / 2.0 - 0.01,
        w / 2.0 + 0.01,
        -d / 2.0 - 0.025,
        d / 2.0,
        h - top_t,
        h,
    );
    b.solid(0, top, &p.body);
    b.solid(
        0,
        Aabb::new(
            -w / 2.0 + 0.02,
            w / 2.0 - 0.02,
            -d / 2.0 + 0.02,
            d / 2.0,
            0.0,
            plinth,
        ),
        &p.body,
    );
    if h < 1.45 {
        b.face(0, top.top_face(2.0));
    }
    b.face(0, body.left_face(1.0));
    b.face(0, body.right_face(1.0));
    let drawers = rng.random_range(0..=2);
    let drawer_h = rng.random_range(0.15..0.22);
    let doors_z0 = plinth + f64::from(drawers) * drawer_h;
    for i in 0..drawers {
        let z0 = plinth + f64::from(i) * drawer_h;
        let z1 = z0 + drawer_h;
        b.solid(
            0,
            Aabb::new(
                -w / 2.0 + 0.018,
                w / 2.0 - 0.018,
                -d / 2.0,
                d / 2.0 - 0.018,
                z1 - 0.008,
                z1 + 0.008,
            ),
            &p.body,
        );
        let name = format!("drawer_{}", drawers - i);
        let link = b.add_link(&name);
        let front = Aabb::new(
            -w / 2.0 + 0.004,
            w / 2.0 - 0.004,
            -d / 2.0 - front_t,
            -d / 2.0,
            z0 + 0.003,
            z1 - 0.003,
        );
        b.solid(link, front, &p.front);
        b.bin(
            link,
            Aabb::new(
                -w / 2.0 + 0.03,
                w / 2.0 - 0.03,
                -d / 2.0,
                d / 2.0 - 0.05,
                z0 + 0.02,
                z1 - 0.03,
            ),
            0.012,
            &p.interior,
        );
        let handle = horizontal_handle(
            &mut b,
            link,
            -0.06,
            0.06,
            -d / 2.0 - front_t,
            z1 - 0.045,
            &p.handle,
        );
        for s in [-1.0, 1.0] {
            let half = (w / 2.0 - 0.09) / 2.0;
            b.face(
                link,
                StickerFace {
                    center: Point3::new(s * (0.08 + half), -d / 2.0 - front_t, (z0 + z1) / 2.0),
                    right: Vector3::x(),
                    up: Vector3::z(),
                    half_right: half,
                    half_up: drawer_h / 2.0 - 0.01,
                    weight: 1.0,
                },
            );
        }
        b.joint(
            &format!("{name}_slide"),
            JointKind::Prismatic,
            0,
            link,
            -Vector3::y(),
            handle,
            rng.random_range(0.6..0.8) * d,
            handle,
            -Vector3::y(),
        );
    }
    let shelf_count = ((h - doors_z0) / 0.35).floor() as u32;
    for i in 1..=shelf_count {
        let z = doors_z0 + (h - top_t - doors_z0) * f64::from(i) / f64::from(shelf_count + 1);
        b.solid(
            0,
            Aabb::new(
                -w / 2.0 + 0.018,
                w / 2.0 - 0.018,
                -d / 2.0 + 0.02,
                d / 2.0 - 0.018,
                z,
                z + 0.016,
            ),
            &p.interior,
        );
    }
    let two_doors = w > 0.8 || drawers == 0 || rng.random_bool(0.4);
    let door_specs: Vec<(f64, f64, bool)> = if two_doors {
        vec![(-w / 2.0, 0.0, true), (0.0, w / 2.0, false)]
    } else {
        let left = rng.random_bool(0.5);
        vec![(-w / 2.0, w / 2.0, left)]
    };
    for (k, (x0, x1, hinge_left)) in door_specs.into_iter().enumerate() {
        let name = if two_doors {
            if k == 0 { "left_door" } else { "right_door" }
        } else {
            "door"
        };
        let link = b.add_link(name);
        let door_box = Aabb::new(
            x0 + 0.003,
            x1 - 0.003,
            -d / 2.0 - front_t,
            -d / 2.0,
            doors_z0 + 0.003,
            h - top_t - 0.003,
        );
        b.solid(link, door_box, &p.front);
        let (hinge_x, axis, free_x, inward) = if hinge_left {
            (x0, -Vector3::z(), x1, -1.0)
        } else {
            (x1, Vector3::z(), x0, 1.0)
        };
        let hz = (doors_z0 + h) / 2.0;
        let handle = vertical_handle(
            &mut b,
            link,
            free_x + inward * 0.05,
            -d / 2.0 - front_t,
            hz - 0.08,
            hz + 0.08,
            &p.handle,
        );
        let mut f = door_box.front_face(1.0);
        f.half_right -= 0.05;
        f.center.x -= inward * 0.05;
        b.face(link, f);
        b.face(link, inner_face(&f, front_t, 1.0));
        b.joint(
            &format!("{name}_hinge"),
            JointKind::Revolute,
            0,
            link,
            axis,
            Point3::new(hinge_x, -d / 2.0 - front_t, 0.0),
            deg(rng, 90.0, 115.0),
            handle,
            -Vector3::y(),
        );
    }
    b.finish(
        Category::StorageFurniture,
        instance,
        [w + 0.02, d + 0.025, h],
        Support::Floor,
    )
}

fn toilet(rng: &mut ChaCha8Rng, instance: String) -> ArticulatedObject {
    let ceramic = jitter(rng, [0.85, 0.85, 0.83], 0.04);
    let seat_m = if rng.random_bool(0.7) {
        ceramic.clone()
    } else {
        jitter(rng, [0.15, 0.15, 0.16], 0.1)
    };
    let wb = rng.random_range(0.34..0.4);
    let d = rng.random_range(0.62..0.72);
    let hb = rng.random_range(0.38..0.43);
    let wt = rng.random_range(0.36..0.46);
    let tank_d = 0.18;
    let ht = hb + rng.random_range(0.33..0.4);
    let mut b = Builder::new();
    let tank = Aabb::new(-wt / 2.0, wt / 2.0, d / 2.0 - tank_d, d / 2.0, 0.0, ht);
    b.solid(0, tank, &ceramic);
    let bowl_y1 = d / 2.0 - tank_d;
    let bowl = Aabb::new(-wb / 2.0, wb / 2.0, -d / 2.0, bowl_y1, 0.0, hb);
    b.solid(0, bowl, &ceramic);
    b.solid(
        0,
        Aabb::new(
            -wb / 2.0 + 0.06,
            wb / 2.0 - 0.06,
            -d / 2.0 + 0.06,
            bowl_y1 - 0.08,
            hb,
            hb + 0.0005,
        ),
        &Material::diffuse([0.3, 0.33, 0.35]),
    );
    b.face(
        0,
        Aabb::new(tank.x0, tank.x1, tank.y0, tank.y1, hb + 0.06, ht).front_face(2.0),
    );
    b.face(0, tank.top_face(1.0));
    b.face(0, bowl.left_face(0.6));
    b.face(0, bowl.right_face(0.6));
    let hinge_y = bowl_y1 - 0.025;
    let seat_t = 0.022;
    let ws = wb - 0.01;
    let seat_y0 = -d / 2.0 + 0.01;
    let ring = 0.075;
    let seat = b.add_link("seat");
    let seat_z0 = hb;
    let seat_z1 = hb + seat_t;
    let side_rings = [
        Aabb::new(
            -ws / 2.0,
            -ws / 2.0 + ring,
            seat_y0,
            hinge_y,
            seat_z0,
            seat_z1,
        ),
        Aabb::new(
            ws / 2.0 - ring,
            ws / 2.0,
            seat_y0,
            hinge_y,
            seat_z0,
            seat_z1,
        ),
    ];
    for r in [
        side_rings[0],
        side_rings[1],
        Aabb::new(
            -ws / 2.0 + ring,
            ws / 2.0 - ring,
            seat_y0,
            seat_y0 + ring,
            seat_z0,
            seat_z1,
        ),
        Aabb::new(
            -ws / 2.0 + ring,
            ws / 2.0 - ring,
            hinge_y - 0.05,
            hinge_y,
            seat_z0,
            seat_z1,
        ),
    ] {
        b.solid(seat, r, &seat_m);
    }
    let front_ring = Aabb::new(
        -ws / 2.0 + ring,
        ws / 2.0 - ring,
        seat_y0,
        seat_y0 + ring,
        seat_z0,
        seat_z1,
    );
    b.face(seat, front_ring.top_face(1.0));
    b.face(seat, front_ring.bottom_face(1.0));
    // The hand lifts the seat at its front: staff may stick markers on the sides of the ring,
    // on top (seen while it is down) and beneath (what faces the room once it is up).
    for r in side_rings {
        b.face(seat, r.top_face(1.0));
        b.face(seat, r.bottom_face(1.0));
    }
    let lid = b.add_link("lid");
    let lid_t = 0.02;
    let lid_box = Aabb::new(
        -ws / 2.0 - 0.005,
        ws / 2.0 + 0.005,
        seat_y0 - 0.01,
        hinge_y,
        seat_z1,
        seat_z1 + lid_t,
    );
    b.solid(lid, lid_box, &seat_m);
    b.face(lid, lid_box.top_face(1.0));
    b.face(lid, lid_box.bottom_face(1.0));
    let lid_joint = b.joint(
        "lid_hinge",
        JointKind::Revolute,
        0,
        lid,
        -Vector3::x(),
        Point3::new(0.0, hinge_y, seat_z1),
        deg(rng, 86.0, 94.0),
        Point3::new(0.0, seat_y0 - 0.01, seat_z1 + lid_t / 2.0),
        -Vector3::y(),
    );
    let seat_joint = b.joint(
        "seat_hinge",
        JointKind::Revolute,
        0,
        seat,
        -Vector3::x(),
        Point3::new(0.0, hinge_y, seat_z0),
        deg(rng, 82.0, 90.0),
        Point3::new(0.0, seat_y0, seat_z0 + seat_t / 2.0),
        -Vector3::y(),
    );
    // The seat can only be lifted with the lid up.
    b.joints[seat_joint].requires = Some(Requirement {
        joint: lid_joint,
        min_fraction: 0.85,
    });
    b.finish(
        Category::Toilet,
        instance,
        [wt.max(wb), d + 0.01, ht],
        Support::Floor,
    )
}

fn sliding_window(rng: &mut ChaCha8Rng, instance: String) -> ArticulatedObject {
    let frame_m = jitter(rng, [0.85, 0.85, 0.84], 0.05);
    let glass = jitter(rng, [0.42, 0.5, 0.55], 0.1);
    let w = rng.random_range(0.8..1.4);
    let h = rng.random_range(0.8..1.3);
    let sill = rng.random_range(0.75..1.0);
    let bar = 0.06;
    let depth = 0.1;
    let mut b = Builder::new();
    let (x0, x1, z0, z1) = (-w / 2.0, w / 2.0, sill, sill + h);
    // The fixed frame sits in the wall opening (the wall face is y = 0).
    b.solid(0, Aabb::new(x0, x1, -0.02, depth, z0, z0 + bar), &frame_m);
    b.solid(0, Aabb::new(x0, x1, -0.02, depth, z1 - bar, z1), &frame_m);
    b.solid(0, Aabb::new(x0, x0 + bar, -0.02, depth, z0, z1), &frame_m);
    b.solid(0, Aabb::new(x1 - bar, x1, -0.02, depth, z0, z1), &frame_m);
    let horizontal = rng.random_bool(0.6);
    let sash = b.add_link("sash");
    let sash_bar = 0.05;
    let (fixed, moving, axis, travel) = if horizontal {
        let mid = 0.0;
        (
            Aabb::new(x0 + bar, mid + 0.02, 0.05, 0.056, z0 + bar, z1 - bar),
            Aabb::new(mid - 0.02, x1 - bar, 0.005, 0.04, z0 + bar, z1 - bar),
            -Vector3::x(),
            rng.random_range(0.5..0.85) * (w / 2.0 - bar),
        )
    } else {
        let mid = (z0 + z1) / 2.0;
        (
            Aabb::new(x0 + bar, x1 - bar, 0.05, 0.056, mid - 0.02, z1 - bar),
            Aabb::new(x0 + bar, x1 - bar, 0.005, 0.04, z0 + bar, mid + 0.02),
            Vector3::z(),
            rng.random_range(0.5..0.85) * (h / 2.0 - bar),
        )
    };
    b.solid(0, fixed, &glass);
    let mut ff = fixed.front_face(1.0);
    ff.center.y = fixed.y0;
    b.face(0, ff);
    let m = moving;
    b.solid(
        sash,
        Aabb::new(m.x0, m.x1, m.y0, m.y1, m.z0, m.z0 + sash_bar),
        &frame_m,
    );
    b.solid(
        sash,
        Aabb::new(m.x0, m.x1, m.y0, m.y1, m.z1 - sash_bar, m.z1),
        &frame_m,
    );
    b.solid(
        sash,
        Aabb::new(m.x0, m.x0 + sash_bar, m.y0, m.y1, m.z0, m.z1),
        &frame_m,
    );
    b.solid(
        sash,
        Aabb::new(m.x1 - sash_bar, m.x1, m.y0, m.y1, m.z0, m.z1),
        &frame_m,
    );
    let pane = Aabb::new(
        m.x0 + sash_bar,
        m.x1 - sash_bar,
        m.y0 + 0.01,
        m.y0 + 0.016,
        m.z0 + sash_bar,
        m.z1 - sash_bar,
    );
    b.solid(sash, pane, &glass);
    b.face(sash, pane.front_face(1.0));
    let handle = if horizontal {
        b.solid(
            sash,
            Aabb::new(
                m.x0 + 0.01,
                m.x0 + 0.04,
                m.y0 - 0.03,
                m.y0,
                (m.z0 + m.z1) / 2.0 - 0.06,
                (m.z0 + m.z1) / 2.0 + 0.06,
            ),
            &frame_m,
        );
        Point3::new(m.x0 + 0.025, m.y0 - 0.03, (m.z0 + m.z1) / 2.0)
    } else {
        b.solid(
            sash,
            Aabb::new(-0.06, 0.06, m.y0 - 0.03, m.y0, m.z1 - 0.04, m.z1 - 0.01),
            &frame_m,
        );
        Point3::new(0.0, m.y0 - 0.03, m.z1 - 0.025)
    };
    b.joint(
        "sash_slide",
        JointKind::Prismatic,
        0,
        sash,
        axis,
        handle,
        travel,
        handle,
        -Vector3::y(),
    );
    b.finish(
        Category::SlidingWindow,
        instance,
        [w, depth + 0.05, z1],
        Support::Wall,
    )
}
