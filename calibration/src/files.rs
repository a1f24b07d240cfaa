//! Calibration files: OpenCV's `FileStorage` YAML for one camera, ROS `camera_info` YAML, and
//! the rig file.
//!
//! Every file is written through OpenCV's own `FileStorage` writer (so OpenCV reads it back),
//! except `camera_info`, whose layout is ROS's (`camera_calibration_parsers`); OpenCV reads that
//! one too. Writes go to a temporary file that is renamed into place.

use std::path::Path;

use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector3};
use opencv::core::{
    FileNode, FileNodeTraitConst, FileStorage, FileStorageTrait, FileStorageTraitConst, Mat,
    MatTraitConst,
};
use opencv::prelude::*;
use pokenet_geom::{BrownConrady, CameraIntrinsics, Rig, RigCamera, StreamKind, Transform};
use serde::Deserialize;

use crate::board::write_atomic;
use crate::{BoardKind, CalibrationError, IntrinsicsReport, RigReport, ViewStatus};

/// The rig file format version this build writes and reads.
pub const RIG_FORMAT_VERSION: u32 = 1;

fn file_error(path: &Path, reason: impl Into<String>) -> CalibrationError {
    CalibrationError::CalibrationFile {
        path: path.to_owned(),
        reason: reason.into(),
    }
}

/// An in-memory YAML `FileStorage` writer.
struct Writer {
    fs: FileStorage,
}

impl Writer {
    fn new() -> Result<Self, CalibrationError> {
        let mode = opencv::core::FileStorage_Mode::WRITE as i32
            | opencv::core::FileStorage_Mode::MEMORY as i32;
        let fs = FileStorage::new(".yaml", mode, "")
            .map_err(CalibrationError::cv("FileStorage::new"))?;
        Ok(Self { fs })
    }

    fn int(&mut self, name: &str, value: i64) -> Result<(), CalibrationError> {
        let value = i32::try_from(value).map_err(|_| {
            CalibrationError::InvalidInput(format!(
                "{name} = {value} does not fit a FileStorage integer"
            ))
        })?;
        self.fs
            .write_i32(name, value)
            .map_err(CalibrationError::cv("FileStorage::write"))
    }

    fn real(&mut self, name: &str, value: f64) -> Result<(), CalibrationError> {
        self.fs
            .write_f64(name, value)
            .map_err(CalibrationError::cv("FileStorage::write"))
    }

    fn text(&mut self, name: &str, value: &str) -> Result<(), CalibrationError> {
        self.fs
            .write_str(name, value)
            .map_err(CalibrationError::cv("FileStorage::write"))
    }

    fn matrix(&mut self, name: &str, rows: usize, data: &[f64]) -> Result<(), CalibrationError> {
        let mat = Mat::from_slice(data)
            .and_then(|m| m.reshape(1, rows as i32).and_then(|m| m.try_clone()))
            .map_err(CalibrationError::cv("Mat::from_slice"))?;
        self.fs
            .write_mat(name, &mat)
            .map_err(CalibrationError::cv("FileStorage::write"))
    }

    fn begin(&mut self, name: &str, seq: bool) -> Result<(), CalibrationError> {
        let flags = if seq {
            opencv::core::FileNode_SEQ
        } else {
            opencv::core::FileNode_MAP
        };
        self.fs
            .start_write_struct(name, flags, "")
            .map_err(CalibrationError::cv("FileStorage::startWriteStruct"))
    }

    fn end(&mut self) -> Result<(), CalibrationError> {
        self.fs
            .end_write_struct()
            .map_err(CalibrationError::cv("FileStorage::endWriteStruct"))
    }

    fn comment(&mut self, text: &str) -> Result<(), CalibrationError> {
        self.fs
            .write_comment(text, false)
            .map_err(CalibrationError::cv("FileStorage::writeComment"))
    }

    fn finish(mut self, path: &Path) -> Result<(), CalibrationError> {
        let text = self
            .fs
            .release_and_get_string()
            .map_err(CalibrationError::cv("FileStorage::releaseAndGetString"))?;
        write_atomic(path, text.as_bytes())
    }

    /// `camera_matrix`, `distortion_coefficients` and the image size of one camera.
    fn camera(&mut self, k: &CameraIntrinsics) -> Result<(), CalibrationError> {
        self.int("image_width", k.width_px.into())?;
        self.int("image_height", k.height_px.into())?;
        let m = k.k_matrix();
        self.matrix("camera_matrix", 3, &row_major3(&m))?;
        self.matrix("distortion_coefficients", 5, &k.distortion.to_array())
    }
}

fn row_major3(m: &Matrix3<f64>) -> Vec<f64> {
    (0..3)
        .flat_map(|r| (0..3).map(move |c| m[(r, c)]))
        .collect()
}

fn row_major4(m: &Matrix4<f64>) -> Vec<f64> {
    (0..4)
        .flat_map(|r| (0..4).map(move |c| m[(r, c)]))
        .collect()
}

/// An OpenCV `FileStorage` opened for reading, with errors naming the file.
struct Reader {
    fs: FileStorage,
}

impl Reader {
    fn open(path: &Path) -> Result<Self, CalibrationError> {
        if let Err(source) = std::fs::metadata(path) {
            return Err(CalibrationError::Io {
                action: "reading",
                path: path.to_owned(),
                source,
            });
        }
        let name = path
            .to_str()
            .ok_or_else(|| file_error(path, "the path is not UTF-8"))?;
        let fs = FileStorage::new(name, opencv::core::FileStorage_Mode::READ as i32, "")
            .map_err(|e| file_error(path, format!("OpenCV cannot parse it: {}", e.message)))?;
        if !fs.is_opened().unwrap_or(false) {
            return Err(file_error(
                path,
                "OpenCV cannot open it as a FileStorage (YAML, XML or JSON)",
            ));
        }
        Ok(Self { fs })
    }

    fn root(&self, name: &str) -> Result<Option<FileNode>, CalibrationError> {
        let node = self
            .fs
            .get(name)
            .map_err(CalibrationError::cv("FileStorage::operator[]"))?;
        Ok((!node.is_none().unwrap_or(true)).then_some(node))
    }
}

fn child(node: &FileNode, name: &str) -> Result<Option<FileNode>, CalibrationError> {
    let n = node
        .get(name)
        .map_err(CalibrationError::cv("FileNode::operator[]"))?;
    Ok((!n.is_none().unwrap_or(true)).then_some(n))
}

fn need(path: &Path, node: Option<FileNode>, field: &str) -> Result<FileNode, CalibrationError> {
    node.ok_or_else(|| file_error(path, format!("field {field} is missing")))
}

fn node_f64(path: &Path, node: &FileNode, field: &str) -> Result<f64, CalibrationError> {
    if !node.is_real().unwrap_or(false) && !node.is_int().unwrap_or(false) {
        return Err(file_error(path, format!("field {field} is not a number")));
    }
    let v = node
        .to_f64()
        .map_err(CalibrationError::cv("FileNode::real"))?;
    if !v.is_finite() {
        return Err(file_error(path, format!("field {field} is not finite")));
    }
    Ok(v)
}

fn node_u32(path: &Path, node: &FileNode, field: &str) -> Result<u32, CalibrationError> {
    if !node.is_int().unwrap_or(false) {
        return Err(file_error(path, format!("field {field} is not an integer")));
    }
    let v = node
        .to_i32()
        .map_err(CalibrationError::cv("FileNode::int"))?;
    u32::try_from(v).map_err(|_| file_error(path, format!("field {field} = {v} is negative")))
}

fn node_string(path: &Path, node: &FileNode, field: &str) -> Result<String, CalibrationError> {
    if !node.is_string().unwrap_or(false) {
        return Err(file_error(path, format!("field {field} is not a string")));
    }
    node.to_string()
        .map_err(CalibrationError::cv("FileNode::string"))
}

/// A matrix node: an `!!opencv-matrix`, or a plain sequence of numbers (or a ROS-style map with
/// `rows`, `cols`, `data`). Returns the values in row-major order.
fn node_matrix(
    path: &Path,
    node: &FileNode,
    field: &str,
    len: &[usize],
) -> Result<Vec<f64>, CalibrationError> {
    let values: Vec<f64> = if node.is_seq().unwrap_or(false) {
        let n = node
            .size()
            .map_err(CalibrationError::cv("FileNode::size"))?;
        (0..n)
            .map(|i| {
                let item = node
                    .at(i as i32)
                    .map_err(CalibrationError::cv("FileNode::operator[]"))?;
                node_f64(path, &item, &format!("{field}[{i}]"))
            })
            .collect::<Result<_, _>>()?
    } else if node.is_map().unwrap_or(false) && child(node, "dt")?.is_none() {
        let data = need(path, child(node, "data")?, &format!("{field}.data"))?;
        node_matrix(path, &data, &format!("{field}.data"), len)?
    } else {
        let mat = node.mat().map_err(|e| {
            file_error(
                path,
                format!("field {field} is not a matrix: {}", e.message),
            )
        })?;
        let mut m = Mat::default();
        mat.convert_to(&mut m, opencv::core::CV_64F, 1.0, 0.0)
            .map_err(CalibrationError::cv("Mat::convertTo"))?;
        let m = m
            .reshape(1, 1)
            .map_err(CalibrationError::cv("Mat::reshape"))?;
        m.data_typed::<f64>()
            .map_err(CalibrationError::cv("Mat::data_typed"))?
            .to_vec()
    };
    if !len.contains(&values.len()) {
        return Err(file_error(
            path,
            format!(
                "field {field} has {} values, expected {}",
                values.len(),
                len.iter()
                    .map(ToString::to_string)
                    .collect::<Vec<_>>()
                    .join(" or ")
            ),
        ));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(file_error(
            path,
            format!("field {field}[{i}] is not finite"),
        ));
    }
    Ok(values)
}

/// Reads `image_width`, `image_height`, `camera_matrix` and `distortion_coefficients` from a node.
fn read_camera(
    path: &Path,
    get: &dyn Fn(&str) -> Result<Option<FileNode>, CalibrationError>,
    prefix: &str,
) -> Result<CameraIntrinsics, CalibrationError> {
    let field = |name: &str| format!("{prefix}{name}");
    let width = node_u32(
        path,
        &need(path, get("image_width")?, &field("image_width"))?,
        &field("image_width"),
    )?;
    let height = node_u32(
        path,
        &need(path, get("image_height")?, &field("image_height"))?,
        &field("image_height"),
    )?;
    let k = node_matrix(
        path,
        &need(path, get("camera_matrix")?, &field("camera_matrix"))?,
        &field("camera_matrix"),
        &[9],
    )?;
    if k[1] != 0.0 || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || (k[8] - 1.0).abs() > 1e-12 {
        return Err(file_error(
            path,
            format!(
                "field {} is not [fx 0 cx; 0 fy cy; 0 0 1] (skew is not supported)",
                field("camera_matrix")
            ),
        ));
    }
    let d = match get("distortion_coefficients")? {
        Some(node) => node_matrix(
            path,
            &node,
            &field("distortion_coefficients"),
            &[0, 4, 5, 8, 12, 14],
        )?,
        None => Vec::new(),
    };
    let distortion = BrownConrady::from_slice(&d).map_err(|e| {
        file_error(
            path,
            format!("field {}: {e}", field("distortion_coefficients")),
        )
    })?;
    CameraIntrinsics::new(width, height, k[0], k[4], k[2], k[5], distortion)
        .map_err(|e| file_error(path, format!("{prefix}camera model: {e}")))
}

/// Writes one camera's calibration in OpenCV's `FileStorage` YAML layout (as OpenCV's
/// `calibration` sample writes it): `image_width`, `image_height`, `camera_matrix`,
/// `distortion_coefficients` (k1 k2 p1 p2 k3), `avg_reprojection_error`,
/// `per_view_reprojection_errors` (used views, in order), their sources, and the board.
pub fn save_intrinsics(path: &Path, report: &IntrinsicsReport) -> Result<(), CalibrationError> {
    let mut w = Writer::new()?;
    w.comment(&format!(
        "pokenet {} intrinsic calibration of {} from {}",
        env!("CARGO_PKG_VERSION"),
        report.camera,
        report.source
    ))?;
    w.text("camera_name", &report.camera)?;
    w.int("nframes", report.used as i64)?;
    w.camera(&report.intrinsics)?;
    let (bx, by) = report.board.inner_corners_xy();
    w.text(
        "board_kind",
        match report.board.kind {
            BoardKind::Charuco => "charuco",
            BoardKind::Chessboard => "chessboard",
        },
    )?;
    w.int("board_width", bx.into())?;
    w.int("board_height", by.into())?;
    w.real("square_size", report.board.square_m)?;
    w.real("avg_reprojection_error", report.rms_px)?;
    let used: Vec<_> = report
        .views
        .iter()
        .filter(|v| v.status == ViewStatus::Used)
        .collect();
    let errors: Vec<f64> = used.iter().map(|v| v.rms_px.unwrap_or(f64::NAN)).collect();
    if !errors.is_empty() {
        w.matrix("per_view_reprojection_errors", errors.len(), &errors)?;
        w.begin("per_view_sources", true)?;
        for v in &used {
            w.text("", &v.source)?;
        }
        w.end()?;
    }
    let s = &report.std_dev;
    w.matrix(
        "std_dev_intrinsics",
        9,
        &[
            s.fx,
            s.fy,
            s.cx,
            s.cy,
            s.distortion[0],
            s.distortion[1],
            s.distortion[2],
            s.distortion[3],
            s.distortion[4],
        ],
    )?;
    w.finish(path)
}

/// Reads one camera's intrinsics from an OpenCV `FileStorage` file (ours, OpenCV's calibration
/// sample's, or any with `image_width`, `image_height`, `camera_matrix` and
/// `distortion_coefficients`; YAML, XML or JSON). Also reads ROS `camera_info` YAML.
pub fn load_intrinsics(path: &Path) -> Result<CameraIntrinsics, CalibrationError> {
    let r = Reader::open(path)?;
    read_camera(path, &|name| r.root(name), "")
}

/// The average reprojection error stored in an intrinsics file, if any.
pub fn load_reprojection_error(path: &Path) -> Result<Option<f64>, CalibrationError> {
    let r = Reader::open(path)?;
    r.root("avg_reprojection_error")?
        .map(|n| node_f64(path, &n, "avg_reprojection_error"))
        .transpose()
}

/// A matrix as ROS writes it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RosMatrix {
    rows: u32,
    cols: u32,
    data: Vec<f64>,
}

/// ROS's `camera_info` YAML (`camera_calibration_parsers`).
#[derive(Debug, Clone, Deserialize)]
struct RosCameraInfo {
    image_width: u32,
    image_height: u32,
    camera_name: String,
    camera_matrix: RosMatrix,
    distortion_model: String,
    distortion_coefficients: RosMatrix,
    rectification_matrix: RosMatrix,
    projection_matrix: RosMatrix,
}

/// Writes one camera's calibration as a ROS `camera_info` YAML (`plumb_bob`, identity
/// rectification, projection `[K | 0]`), in the layout ROS's `camera_calibration_parsers` write
/// (matrices as `rows`, `cols`, flow-style `data`), with a YAML directive so that OpenCV's
/// `FileStorage` reads it too.
pub fn save_camera_info(
    path: &Path,
    camera: &str,
    k: &CameraIntrinsics,
) -> Result<(), CalibrationError> {
    let matrix = |name: &str, rows: u32, cols: u32, data: &[f64]| {
        let values: Vec<String> = data.iter().map(|v| format!("{v:?}")).collect();
        format!(
            "{name}:\n  rows: {rows}\n  cols: {cols}\n  data: [{}]\n",
            values.join(", ")
        )
    };
    let plain = !camera.is_empty()
        && camera
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "_-./".contains(c));
    let name = if plain {
        camera.to_owned()
    } else {
        format!("\"{}\"", camera.replace('\\', "\\\\").replace('"', "\\\""))
    };
    let mut text = format!(
        "%YAML 1.1\n---\nimage_width: {}\nimage_height: {}\ncamera_name: {name}\n",
        k.width_px, k.height_px
    );
    text += &matrix("camera_matrix", 3, 3, &row_major3(&k.k_matrix()));
    text += "distortion_model: plumb_bob\n";
    text += &matrix("distortion_coefficients", 1, 5, &k.distortion.to_array());
    text += &matrix(
        "rectification_matrix",
        3,
        3,
        &row_major3(&Matrix3::identity()),
    );
    text += &matrix(
        "projection_matrix",
        3,
        4,
        &[
            k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
    );
    write_atomic(path, text.as_bytes())
}

/// Reads a ROS `camera_info` YAML.
pub fn load_camera_info(path: &Path) -> Result<(String, CameraIntrinsics), CalibrationError> {
    let text = std::fs::read_to_string(path).map_err(|source| CalibrationError::Io {
        action: "reading",
        path: path.to_owned(),
        source,
    })?;
    let info: RosCameraInfo =
        serde_yaml_ng::from_str(&text).map_err(|e| file_error(path, e.to_string()))?;
    if info.distortion_model != "plumb_bob" && info.distortion_model != "rational_polynomial" {
        return Err(file_error(
            path,
            format!(
                "field distortion_model: {:?} is not supported (plumb_bob)",
                info.distortion_model
            ),
        ));
    }
    for (field, m, rows, cols) in [
        ("camera_matrix", &info.camera_matrix, 3, 3),
        ("rectification_matrix", &info.rectification_matrix, 3, 3),
        ("projection_matrix", &info.projection_matrix, 3, 4),
    ] {
        if m.rows != rows || m.cols != cols || m.data.len() != (rows * cols) as usize {
            return Err(file_error(
                path,
                format!("field {field} must be {rows}×{cols}"),
            ));
        }
    }
    let m = &info.camera_matrix;
    let d = BrownConrady::from_slice(&info.distortion_coefficients.data)
        .map_err(|e| file_error(path, format!("field distortion_coefficients: {e}")))?;
    let k = CameraIntrinsics::new(
        info.image_width,
        info.image_height,
        m.data[0],
        m.data[4],
        m.data[2],
        m.data[5],
        d,
    )
    .map_err(|e| file_error(path, format!("camera model: {e}")))?;
    Ok((info.camera_name, k))
}

/// Writes the rig file: every stream's intrinsics and its `<name>_from_<reference>` transform
/// (4×4, metres; `p_in_camN = camN_from_cam0 · p_in_cam0`), with the calibration's figures when a
/// report is given. OpenCV `FileStorage` YAML.
pub fn save_rig(
    path: &Path,
    rig: &Rig,
    report: Option<&RigReport>,
) -> Result<(), CalibrationError> {
    rig.validate()
        .map_err(|e| file_error(path, e.to_string()))?;
    let reference = &rig.cameras[0].name;
    let mut w = Writer::new()?;
    w.comment(&format!(
        "pokenet {} rig calibration; transforms map points from {reference} to each camera",
        env!("CARGO_PKG_VERSION")
    ))?;
    w.text("format", "pokenet-rig")?;
    w.int("format_version", RIG_FORMAT_VERSION.into())?;
    w.text("rig_id", &rig.id)?;
    w.text("reference", reference)?;
    if let Some(report) = report {
        w.text("source", &report.source)?;
    }
    w.begin("cameras", true)?;
    for cam in &rig.cameras {
        w.begin("", false)?;
        w.text("name", &cam.name)?;
        w.text(
            "kind",
            match cam.kind {
                StreamKind::Color => "color",
                StreamKind::Depth => "depth",
            },
        )?;
        if let Some(dev) = &cam.device_of {
            w.text("device_of", dev)?;
        }
        w.camera(&cam.intrinsics)?;
        let t: Transform<pokenet_geom::frame::Camera, pokenet_geom::frame::Camera> =
            cam.camera_from_rig.relabel();
        w.matrix(
            &format!("{}_from_{reference}", cam.name),
            4,
            &row_major4(&t.to_matrix()),
        )?;
        if let Some(report) = report {
            if let Some(c) = report.cameras.iter().find(|c| c.camera == cam.name) {
                w.real("intrinsics_rms_px", c.rms_px)?;
                w.int("intrinsics_views", c.used as i64)?;
            }
            if let Some(p) = report.pairs.iter().find(|p| p.camera == cam.name) {
                w.real("stereo_rms_px", p.stereo_rms_px)?;
                w.int("stereo_views", p.shared_views as i64)?;
            }
            if let Some(i) = rig.cameras.iter().position(|c| c.name == cam.name)
                && let Some(rms) = report.refined_rms_px.get(i)
            {
                w.real("refined_rms_px", *rms)?;
            }
            if report.from_device.contains(&cam.name) {
                w.text("extrinsics_from", "device")?;
            }
        }
        w.end()?;
    }
    w.end()?;
    w.finish(path)
}

/// Reads a rig file written by [`save_rig`].
pub fn load_rig(path: &Path) -> Result<Rig, CalibrationError> {
    let r = Reader::open(path)?;
    let format = node_string(path, &need(path, r.root("format")?, "format")?, "format")?;
    if format != "pokenet-rig" {
        return Err(file_error(
            path,
            format!("field format is {format:?}, not \"pokenet-rig\""),
        ));
    }
    let version = node_u32(
        path,
        &need(path, r.root("format_version")?, "format_version")?,
        "format_version",
    )?;
    if version != RIG_FORMAT_VERSION {
        return Err(file_error(
            path,
            format!(
                "field format_version: version {version} is not supported (this build reads {RIG_FORMAT_VERSION})"
            ),
        ));
    }
    let id = node_string(path, &need(path, r.root("rig_id")?, "rig_id")?, "rig_id")?;
    let reference = node_string(
        path,
        &need(path, r.root("reference")?, "reference")?,
        "reference",
    )?;
    let list = need(path, r.root("cameras")?, "cameras")?;
    if !list.is_seq().unwrap_or(false) {
        return Err(file_error(path, "field cameras is not a list"));
    }
    let n = list
        .size()
        .map_err(CalibrationError::cv("FileNode::size"))?;
    let mut cameras = Vec::new();
    for i in 0..n {
        let node = list
            .at(i as i32)
            .map_err(CalibrationError::cv("FileNode::operator[]"))?;
        let prefix = format!("cameras[{i}].");
        let get = |name: &str| child(&node, name);
        let name = node_string(
            path,
            &need(path, get("name")?, &format!("{prefix}name"))?,
            &format!("{prefix}name"),
        )?;
        let kind = match node_string(
            path,
            &need(path, get("kind")?, &format!("{prefix}kind"))?,
            &format!("{prefix}kind"),
        )?
        .as_str()
        {
            "color" => StreamKind::Color,
            "depth" => StreamKind::Depth,
            other => {
                return Err(file_error(
                    path,
                    format!("field {prefix}kind is {other:?}, expected color or depth"),
                ));
            }
        };
        let device_of = get("device_of")?
            .map(|n| node_string(path, &n, &format!("{prefix}device_of")))
            .transpose()?;
        let intrinsics = read_camera(path, &get, &prefix)?;
        let key = format!("{name}_from_{reference}");
        let m = node_matrix(
            path,
            &need(path, get(&key)?, &format!("{prefix}{key}"))?,
            &format!("{prefix}{key}"),
            &[16],
        )?;
        let camera_from_rig = transform_from_row_major(&m)
            .map_err(|reason| file_error(path, format!("field {prefix}{key}: {reason}")))?;
        cameras.push(RigCamera {
            name,
            kind,
            device_of,
            intrinsics,
            camera_from_rig,
        });
    }
    if cameras.first().map(|c| &c.name) != Some(&reference) {
        return Err(file_error(
            path,
            format!("field reference: the first camera must be the reference {reference:?}"),
        ));
    }
    let rig = Rig { id, cameras };
    rig.validate()
        .map_err(|e| file_error(path, e.to_string()))?;
    Ok(rig)
}

/// A rigid transform from a row-major 4×4 matrix, checking it is one.
fn transform_from_row_major<To, From>(m: &[f64]) -> Result<Transform<To, From>, String> {
    let m = Matrix4::from_row_slice(m);
    let r = m.fixed_view::<3, 3>(0, 0).into_owned();
    if (r.transpose() * r - Matrix3::identity()).abs().max() > 1e-6
        || (r.determinant() - 1.0).abs() > 1e-6
    {
        return Err("the rotation part is not a rotation".into());
    }
    if (m.row(3) - nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0))
        .abs()
        .max()
        > 1e-9
    {
        return Err("the last row is not [0 0 0 1]".into());
    }
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    Ok(Transform::from_parts(
        Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        rotation,
    ))
}

#[cfg(test)]
// Round trips must be exact.
#[allow(clippy::float_cmp)]
mod tests {
    use super::*;
    use crate::{Board, Coverage, IntrinsicsStdDev, ViewReport};

    fn intrinsics() -> CameraIntrinsics {
        let d = BrownConrady::from_slice(&[-0.26, 0.08, 0.0012, -0.0003, 0.01]).unwrap();
        CameraIntrinsics::new(1280, 720, 912.5, 911.75, 641.25, 359.5, d).unwrap()
    }

    fn report() -> IntrinsicsReport {
        IntrinsicsReport {
            camera: "cam0".into(),
            source: "take.mcap".into(),
            board: Board::charuco(10, 7, 0.05, 0.0375, "DICT_4X4_50").unwrap(),
            intrinsics: intrinsics(),
            std_dev: IntrinsicsStdDev::default(),
            rms_px: 0.21,
            frames: 3,
            detected: 2,
            used: 2,
            views: (0..3)
                .map(|i| ViewReport {
                    source: format!("frame {i}"),
                    index: i,
                    timestamp_ns: None,
                    corners: 40,
                    status: if i == 1 {
                        ViewStatus::Blurred
                    } else {
                        ViewStatus::Used
                    },
                    rms_px: Some(0.2 + i as f64 * 0.01),
                    tilt_deg: None,
                })
                .collect(),
            coverage: Coverage::default(),
            warnings: vec![],
            used_views: vec![],
            residuals: vec![],
        }
    }

    #[test]
    fn intrinsics_round_trip_through_opencv_filestorage() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cam.yaml");
        save_intrinsics(&path, &report()).unwrap();
        assert_eq!(load_intrinsics(&path).unwrap(), intrinsics());
        assert_eq!(load_reprojection_error(&path).unwrap(), Some(0.21));
        // OpenCV's own reader sees the layout of its calibration sample.
        let fs = FileStorage::new(
            path.to_str().unwrap(),
            opencv::core::FileStorage_Mode::READ as i32,
            "",
        )
        .unwrap();
        let k = fs.get("camera_matrix").unwrap().mat().unwrap();
        assert_eq!((k.rows(), k.cols()), (3, 3));
        assert_eq!(*k.at_2d::<f64>(0, 0).unwrap(), 912.5);
        assert_eq!(*k.at_2d::<f64>(1, 2).unwrap(), 359.5);
        let d = fs.get("distortion_coefficients").unwrap().mat().unwrap();
        assert_eq!(d.total(), 5);
        assert_eq!(fs.get("image_width").unwrap().to_i32().unwrap(), 1280);
        let per_view = fs
            .get("per_view_reprojection_errors")
            .unwrap()
            .mat()
            .unwrap();
        assert_eq!(per_view.rows(), 2, "only used views");
        assert_eq!(*per_view.at_2d::<f64>(1, 0).unwrap(), 0.22);
    }

    #[test]
    fn opencvs_own_calibration_file_loads() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../samples/opencv-stereo/left_intrinsics.yml");
        let k = load_intrinsics(&path).unwrap();
        assert_eq!((k.width_px, k.height_px), (640, 480));
        assert!(
            (k.fx - 535.915_733_961_632).abs() < 1e-9
                && (k.cy - 235.570_829_097_881_73).abs() < 1e-9
        );
        assert!((k.distortion.k1 + 0.266_372_609_096_606_8).abs() < 1e-12);
        assert!(
            (load_reprojection_error(&path).unwrap().unwrap() - 0.392_590_989_755_813_64).abs()
                < 1e-12
        );
    }

    #[test]
    fn camera_info_round_trips_and_opencv_reads_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cam.camera_info.yaml");
        save_camera_info(&path, "cam0", &intrinsics()).unwrap();
        let (name, k) = load_camera_info(&path).unwrap();
        assert_eq!(name, "cam0");
        let odd = dir.path().join("odd.yaml");
        save_camera_info(&odd, "left \"cam\": 1", &intrinsics()).unwrap();
        assert_eq!(load_camera_info(&odd).unwrap().0, "left \"cam\": 1");
        assert_eq!(k, intrinsics());
        // OpenCV's FileStorage parses ROS's layout too (matrices as rows/cols/data maps).
        assert_eq!(load_intrinsics(&path).unwrap(), intrinsics());
    }

    fn rig() -> Rig {
        let mut depth = intrinsics();
        depth.distortion = BrownConrady::none();
        let t = |x: f64, yaw: f64| {
            Transform::from_parts(
                Vector3::new(x, 0.01, -0.02),
                UnitQuaternion::from_euler_angles(0.01, yaw, -0.02),
            )
        };
        Rig {
            id: "lab-a".into(),
            cameras: vec![
                RigCamera {
                    name: "cam0".into(),
                    kind: StreamKind::Color,
                    device_of: None,
                    intrinsics: intrinsics(),
                    camera_from_rig: Transform::identity(),
                },
                RigCamera {
                    name: "cam0_depth".into(),
                    kind: StreamKind::Depth,
                    device_of: Some("cam0".into()),
                    intrinsics: depth,
                    camera_from_rig: t(-0.015, 0.0),
                },
                RigCamera {
                    name: "cam1".into(),
                    kind: StreamKind::Color,
                    device_of: None,
                    intrinsics: intrinsics(),
                    camera_from_rig: t(-1.2, 0.7),
                },
            ],
        }
    }

    #[test]
    fn rig_round_trips_and_opencv_reads_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rig.yaml");
        let rig = rig();
        save_rig(&path, &rig, None).unwrap();
        let back = load_rig(&path).unwrap();
        assert_eq!(back.id, rig.id);
        for (a, b) in back.cameras.iter().zip(&rig.cameras) {
            assert_eq!(
                (&a.name, a.kind, &a.device_of, a.intrinsics),
                (&b.name, b.kind, &b.device_of, b.intrinsics)
            );
            let (angle, dist) = a.camera_from_rig.distance_to(&b.camera_from_rig);
            assert!(angle < 1e-12 && dist < 1e-12);
        }
        let fs = FileStorage::new(
            path.to_str().unwrap(),
            opencv::core::FileStorage_Mode::READ as i32,
            "",
        )
        .unwrap();
        let cam1 = fs.get("cameras").unwrap().at(2).unwrap();
        let m = cam1.get("cam1_from_cam0").unwrap().mat().unwrap();
        assert_eq!((m.rows(), m.cols()), (4, 4));
        assert_eq!(*m.at_2d::<f64>(0, 3).unwrap(), -1.2);
    }

    #[test]
    fn bad_calibration_files_name_the_file_and_field() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rig.yaml");
        save_rig(&path, &rig(), None).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let broken = dir.path().join("broken.yaml");
        std::fs::write(&broken, text.replace("cam1_from_cam0", "cam9_from_cam0")).unwrap();
        let e = load_rig(&broken).unwrap_err().to_string();
        assert!(
            e.contains("cameras[2].cam1_from_cam0 is missing") && e.contains("broken.yaml"),
            "{e}"
        );
        std::fs::write(&broken, text.replace("kind: color", "kind: thermal")).unwrap();
        let e = load_rig(&broken).unwrap_err().to_string();
        assert!(
            e.contains("cameras[0].kind") && e.contains("thermal"),
            "{e}"
        );
        std::fs::write(
            &broken,
            "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: [1, 2]\n",
        )
        .unwrap();
        let e = load_intrinsics(&broken).unwrap_err().to_string();
        assert!(
            e.contains("camera_matrix has 2 values") && e.contains("broken.yaml"),
            "{e}"
        );
        std::fs::write(&broken, "%YAML:1.0\n---\nimage_width: 640\n").unwrap();
        let e = load_intrinsics(&broken).unwrap_err().to_string();
        assert!(e.contains("field image_height is missing"), "{e}");
        std::fs::write(&broken, "not: [valid\n").unwrap();
        let e = load_intrinsics(&broken).unwrap_err().to_string();
        assert!(e.contains("broken.yaml"), "{e}");
        let e = load_rig(&dir.path().join("missing.yaml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.yaml"), "{e}");
    }
}
