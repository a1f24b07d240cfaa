//! The live view: a Foxglove WebSocket server that shows downscaled frames (markers outlined)
//! and the recorder's warnings while a take is recorded. Connect Foxglove to `ws://HOST:PORT`.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, PoisonError};

use foxglove::messages::{CompressedImage, Log, RawImage, log::Level};
use foxglove::{Channel, Context, WebSocketServerHandle};
use prost::bytes::Bytes;

use crate::error::{CaptureError, Result};
use crate::layout::timestamp;

/// The topic of a stream's preview: `/NAME/preview` (`foxglove.CompressedImage` JPEG for colour,
/// `foxglove.RawImage` `16UC1` for depth).
#[must_use]
pub fn preview_topic(stream: &str) -> String {
    format!("/{stream}/preview")
}

/// The topic of the recorder's warnings (`foxglove.Log`).
pub const STATUS_TOPIC: &str = "/recorder/status";

enum PreviewChannel {
    Jpeg(Channel<CompressedImage>),
    Depth(Channel<RawImage>),
}

/// A running live view. Publishing costs nothing while no client is connected (previews are
/// only made for connected clients). The server stops when this is dropped.
pub struct LiveView {
    context: Arc<Context>,
    server: Option<WebSocketServerHandle>,
    port: u16,
    host: String,
    channels: Mutex<BTreeMap<String, PreviewChannel>>,
    status: Channel<Log>,
}

impl std::fmt::Debug for LiveView {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveView")
            .field("host", &self.host)
            .field("port", &self.port)
            .finish_non_exhaustive()
    }
}

impl LiveView {
    /// Starts the server on `host:port` (`port` 0: any free port, see [`Self::port`]).
    pub fn start(host: &str, port: u16) -> Result<Self> {
        let context = Context::new();
        let server = context
            .websocket_server()
            .name("pokenet capture")
            .bind(host, port)
            .start_blocking()
            .map_err(|source| CaptureError::LiveView { port, source })?;
        let port = server.port();
        let status = context.channel_builder(STATUS_TOPIC).build::<Log>();
        Ok(Self {
            context,
            server: Some(server),
            port,
            host: host.to_owned(),
            channels: Mutex::new(BTreeMap::new()),
            status,
        })
    }

    /// The port the server listens on.
    #[must_use]
    pub fn port(&self) -> u16 {
        self.port
    }

    /// The address to give Foxglove: `ws://HOST:PORT`.
    #[must_use]
    pub fn url(&self) -> String {
        format!("ws://{}:{}", self.host, self.port)
    }

    /// Connected clients.
    #[must_use]
    pub fn clients(&self) -> usize {
        self.server
            .as_ref()
            .map_or(0, WebSocketServerHandle::client_count)
    }

    /// Declares a stream's preview channel (so clients see it before the first frame).
    pub(crate) fn add_stream(&self, stream: &str, depth: bool) {
        let mut channels = self.channels.lock().unwrap_or_else(PoisonError::into_inner);
        let builder = self.context.channel_builder(preview_topic(stream));
        let ch = if depth {
            PreviewChannel::Depth(builder.build::<RawImage>())
        } else {
            PreviewChannel::Jpeg(builder.build::<CompressedImage>())
        };
        channels.insert(stream.to_owned(), ch);
    }

    /// Whether a client subscribed to the stream's preview.
    pub(crate) fn wants(&self, stream: &str) -> bool {
        let channels = self.channels.lock().unwrap_or_else(PoisonError::into_inner);
        channels.get(stream).is_some_and(|c| match c {
            PreviewChannel::Jpeg(c) => c.has_sinks(),
            PreviewChannel::Depth(c) => c.has_sinks(),
        })
    }

    pub(crate) fn publish_jpeg(&self, stream: &str, timestamp_ns: u64, jpeg: Vec<u8>) {
        let channels = self.channels.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(PreviewChannel::Jpeg(c)) = channels.get(stream) {
            c.log(&CompressedImage {
                timestamp: Some(timestamp(timestamp_ns)),
                frame_id: stream.to_owned(),
                data: Bytes::from(jpeg),
                format: "jpeg".into(),
            });
        }
    }

    pub(crate) fn publish_depth(
        &self,
        stream: &str,
        timestamp_ns: u64,
        width: u32,
        height: u32,
        depth_mm: &[u16],
    ) {
        let channels = self.channels.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(PreviewChannel::Depth(c)) = channels.get(stream) {
            c.log(&RawImage {
                timestamp: Some(timestamp(timestamp_ns)),
                frame_id: stream.to_owned(),
                width,
                height,
                encoding: "16UC1".into(),
                step: width * 2,
                data: Bytes::from(crate::image::depth_to_le_bytes(depth_mm)),
            });
        }
    }

    /// Publishes a warning (or, with `warning` false, a notice) on [`STATUS_TOPIC`].
    pub(crate) fn publish_status(&self, timestamp_ns: u64, message: &str, warning: bool) {
        self.status.log(&Log {
            timestamp: Some(timestamp(timestamp_ns)),
            level: if warning { Level::Warning } else { Level::Info } as i32,
            message: message.to_owned(),
            name: "pokenet capture".into(),
            file: String::new(),
            line: 0,
        });
    }
}

impl Drop for LiveView {
    fn drop(&mut self) {
        if let Some(server) = self.server.take() {
            // The server's tasks end on their own runtime; do not wait for clients.
            server.stop().detach_all();
        }
    }
}
