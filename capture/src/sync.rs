//! Grouping the frames of a take's streams into synchronised sets.

use std::collections::BTreeMap;

use pokenet_geom::StreamKind;
use serde::{Deserialize, Serialize};

use crate::error::{CaptureError, Result};
use crate::reader::{Frame, Frames, Take};
use crate::scan::{self, Damage, ScanOptions, StopAt};

/// How [`Take::frame_sets`] groups frames.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SyncOptions {
    /// The stream whose frames drive the sets (default: the first depth stream, else the
    /// reference camera, camera 0).
    pub reference: Option<String>,
    /// Largest |Δt| between a reference frame and a frame paired with it, ns (default: 0.45 ×
    /// the reference stream's median frame period).
    pub tolerance_ns: Option<u64>,
    /// Skip sets that miss a stream (they are still counted in the report).
    pub require_complete: bool,
}

/// Per-stream counts of a synchronisation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StreamSyncStats {
    /// Frames of the stream.
    pub frames: u64,
    /// Frames the device dropped: sequence gaps, or where every sequence is 0, timestamp gaps
    /// longer than 1.5 median periods (see [`count_dropped`]).
    pub dropped: u64,
    /// Frames in a set. For the reference stream: frames whose set is complete.
    pub paired: u64,
    /// `frames - paired`.
    pub unpaired: u64,
}

/// What a synchronisation found.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SyncReport {
    /// The reference stream.
    pub reference: String,
    /// The tolerance used, ns.
    pub tolerance_ns: u64,
    /// The reference stream's median frame period, ns (`None` with fewer than 2 frames).
    pub reference_period_ns: Option<u64>,
    /// Sets planned (one per reference frame).
    pub sets: u64,
    /// Sets with every stream.
    pub complete_sets: u64,
    /// Sets that miss at least one stream.
    pub sets_missing: u64,
    /// Per stream.
    pub streams: BTreeMap<String, StreamSyncStats>,
}

/// One planned set: which frame of each stream goes with one reference frame.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PlannedSet {
    /// Position of the set, in reference time order.
    pub index: usize,
    /// Timestamp of the reference frame, ns.
    pub reference_timestamp_ns: u64,
    /// Stream → index of its frame in the list given to [`plan_sync`] (the reference stream
    /// included).
    pub members: BTreeMap<String, usize>,
    /// Streams without a frame in this set.
    pub missing: Vec<String>,
}

/// The result of [`plan_sync`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SyncPlan {
    /// The sets, in reference time order.
    pub sets: Vec<PlannedSet>,
    /// Stream → for each of its frames (in the order given), the set it belongs to.
    pub assignment: BTreeMap<String, Vec<Option<usize>>>,
    /// The counts.
    pub report: SyncReport,
}

/// `(stream name, [(timestamp_ns, sequence)])`: the message headers of one stream's frames, in
/// file order, as [`plan_sync`] takes them.
pub type StreamFrameHeaders = (String, Vec<(u64, u32)>);

/// The median of the positive differences between consecutive (time-sorted) timestamps.
#[must_use]
pub fn median_period_ns(timestamps_ns: &[u64]) -> Option<u64> {
    let mut t = timestamps_ns.to_vec();
    t.sort_unstable();
    let mut d: Vec<u64> = t
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|d| *d > 0)
        .collect();
    if d.is_empty() {
        return None;
    }
    d.sort_unstable();
    let n = d.len();
    Some(if n % 2 == 1 {
        d[n / 2]
    } else {
        d[n / 2 - 1] / 2 + d[n / 2] / 2 + (d[n / 2 - 1] % 2 + d[n / 2] % 2) / 2
    })
}

/// Frames a device dropped, from `(timestamp_ns, sequence)` of its frames: the sum of the
/// sequence gaps (a sequence that does not increase counts as no gap). When every sequence is
/// 0 (a device without frame counter), each timestamp gap longer than 1.5 median periods counts
/// as `round(gap / period) - 1` dropped frames.
#[must_use]
pub fn count_dropped(frames: &[(u64, u32)]) -> u64 {
    let mut sorted = frames.to_vec();
    sorted.sort_by_key(|f| f.0);
    if sorted.iter().any(|f| f.1 != 0) {
        return sorted
            .windows(2)
            .map(|w| {
                if w[1].1 > w[0].1 {
                    u64::from(w[1].1 - w[0].1 - 1)
                } else {
                    0
                }
            })
            .sum();
    }
    let times: Vec<u64> = sorted.iter().map(|f| f.0).collect();
    let Some(period) = median_period_ns(&times) else {
        return 0;
    };
    times
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|gap| u128::from(*gap) * 2 > u128::from(period) * 3)
        .map(|gap| ((gap + period / 2) / period).saturating_sub(1).max(1))
        .sum()
}

/// The default tolerance for a reference period: 0.45 periods (unbounded without a period, so
/// single frames pair by mutual nearness alone).
#[must_use]
pub fn default_tolerance_ns(reference_period_ns: Option<u64>) -> u64 {
    reference_period_ns.map_or(u64::MAX, |p| p.saturating_mul(45) / 100)
}

/// Index into `sorted` (ascending by time) of the entry nearest to `t`; ties go to the
/// earlier entry.
fn nearest(sorted: &[(u64, usize)], t: u64) -> Option<usize> {
    if sorted.is_empty() {
        return None;
    }
    let p = sorted.partition_point(|e| e.0 < t);
    if p == 0 {
        return Some(0);
    }
    if p == sorted.len() {
        return Some(p - 1);
    }
    let before = t - sorted[p - 1].0;
    let after = sorted[p].0 - t;
    Some(if after < before { p } else { p - 1 })
}

fn time_sorted(frames: &[(u64, u32)]) -> Vec<(u64, usize)> {
    let mut v: Vec<(u64, usize)> = frames.iter().enumerate().map(|(i, f)| (f.0, i)).collect();
    v.sort_by_key(|e| e.0);
    v
}

/// Plans the frame sets of a take from the `(timestamp_ns, sequence)` of every frame of every
/// stream (each list in file order).
///
/// Every frame of the `reference` stream drives one set. For each other stream, the frame with
/// the nearest timestamp joins the set if `|Δt| ≤ tolerance` **and** the pairing is mutual:
/// that frame's nearest reference frame is this one. So where a stream dropped a frame, the set
/// misses that stream instead of borrowing the neighbour across the gap. `tolerance_ns` `None`
/// is [`default_tolerance_ns`] of the reference's median period.
pub fn plan_sync(
    streams: &[StreamFrameHeaders],
    reference: &str,
    tolerance_ns: Option<u64>,
) -> Result<SyncPlan> {
    let Some((_, ref_frames)) = streams.iter().find(|(n, _)| n == reference) else {
        return Err(CaptureError::UnknownStream {
            path: "<sync plan>".into(),
            stream: reference.to_owned(),
            known: streams
                .iter()
                .map(|(n, _)| n.as_str())
                .collect::<Vec<_>>()
                .join(", "),
        });
    };
    let ref_times: Vec<u64> = ref_frames.iter().map(|f| f.0).collect();
    let period = median_period_ns(&ref_times);
    let tolerance = tolerance_ns.unwrap_or_else(|| default_tolerance_ns(period));
    let ref_sorted = time_sorted(ref_frames);

    let mut sets: Vec<PlannedSet> = ref_sorted
        .iter()
        .enumerate()
        .map(|(index, &(t, fi))| PlannedSet {
            index,
            reference_timestamp_ns: t,
            members: BTreeMap::from([(reference.to_owned(), fi)]),
            missing: Vec::new(),
        })
        .collect();
    let mut assignment: BTreeMap<String, Vec<Option<usize>>> = BTreeMap::new();
    let mut ref_assign = vec![None; ref_frames.len()];
    for (set, &(_, fi)) in ref_sorted.iter().enumerate() {
        ref_assign[fi] = Some(set);
    }
    assignment.insert(reference.to_owned(), ref_assign);

    let mut report = SyncReport {
        reference: reference.to_owned(),
        tolerance_ns: tolerance,
        reference_period_ns: period,
        ..SyncReport::default()
    };
    for (name, frames) in streams {
        if name == reference {
            continue;
        }
        let sorted = time_sorted(frames);
        let mut assign = vec![None; frames.len()];
        let mut paired = 0u64;
        for (set, &(rt, _)) in ref_sorted.iter().enumerate() {
            let Some(j) = nearest(&sorted, rt) else {
                sets[set].missing.push(name.clone());
                continue;
            };
            let (st, fi) = sorted[j];
            let mutual = nearest(&ref_sorted, st) == Some(set);
            if mutual && rt.abs_diff(st) <= tolerance && assign[fi].is_none() {
                assign[fi] = Some(set);
                sets[set].members.insert(name.clone(), fi);
                paired += 1;
            } else {
                sets[set].missing.push(name.clone());
            }
        }
        let n = frames.len() as u64;
        report.streams.insert(
            name.clone(),
            StreamSyncStats {
                frames: n,
                dropped: count_dropped(frames),
                paired,
                unpaired: n - paired,
            },
        );
        assignment.insert(name.clone(), assign);
    }
    let complete = sets.iter().filter(|s| s.missing.is_empty()).count() as u64;
    report.sets = sets.len() as u64;
    report.complete_sets = complete;
    report.sets_missing = report.sets - complete;
    let n = ref_frames.len() as u64;
    report.streams.insert(
        reference.to_owned(),
        StreamSyncStats {
            frames: n,
            dropped: count_dropped(ref_frames),
            paired: complete,
            unpaired: n - complete,
        },
    );
    Ok(SyncPlan {
        sets,
        assignment,
        report,
    })
}

/// One synchronised set of frames.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameSet {
    /// Position of the set among all planned sets (skipped sets keep their index).
    pub index: usize,
    /// Timestamp of the reference frame, ns.
    pub reference_timestamp_ns: u64,
    /// Stream → its frame.
    pub frames: BTreeMap<String, Frame>,
    /// Streams without a frame in this set.
    pub missing: Vec<String>,
}

struct PendingSet {
    set: FrameSet,
    remaining: usize,
}

/// The iterator of [`Take::frame_sets`]: streams frames and yields each set as soon as all its
/// members arrived (memory stays bounded by the sets in flight), in set order.
pub struct FrameSets {
    frames: Frames,
    plan: SyncPlan,
    ordinals: BTreeMap<String, usize>,
    pending: BTreeMap<usize, PendingSet>,
    next: usize,
    require_complete: bool,
    trailing: Option<CaptureError>,
    input_done: bool,
}

impl std::fmt::Debug for FrameSets {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameSets")
            .field("report", &self.plan.report)
            .field("next", &self.next)
            .finish_non_exhaustive()
    }
}

impl FrameSets {
    /// The counts of the plan (known before the first set).
    #[must_use]
    pub fn report(&self) -> &SyncReport {
        &self.plan.report
    }

    /// The plan.
    #[must_use]
    pub fn plan(&self) -> &SyncPlan {
        &self.plan
    }

    fn skipped(&self, set: usize) -> bool {
        self.require_complete && !self.plan.sets[set].missing.is_empty()
    }

    /// Advances `next` past skipped sets and returns the next set if it is complete.
    fn ready(&mut self) -> Option<FrameSet> {
        while self.next < self.plan.sets.len() && self.skipped(self.next) {
            self.next += 1;
        }
        if self
            .pending
            .get(&self.next)
            .is_some_and(|p| p.remaining == 0)
        {
            let p = self.pending.remove(&self.next)?;
            self.next += 1;
            return Some(p.set);
        }
        None
    }

    fn accept(&mut self, frame: Frame) {
        let ordinal = self.ordinals.entry(frame.stream.clone()).or_insert(0);
        let k = *ordinal;
        *ordinal += 1;
        let Some(set) = self
            .plan
            .assignment
            .get(&frame.stream)
            .and_then(|a| a.get(k).copied().flatten())
        else {
            return;
        };
        if self.skipped(set) || set < self.next {
            return;
        }
        let planned = &self.plan.sets[set];
        let entry = self.pending.entry(set).or_insert_with(|| PendingSet {
            set: FrameSet {
                index: set,
                reference_timestamp_ns: planned.reference_timestamp_ns,
                frames: BTreeMap::new(),
                missing: planned.missing.clone(),
            },
            remaining: planned.members.len(),
        });
        if entry
            .set
            .frames
            .insert(frame.stream.clone(), frame)
            .is_none()
        {
            entry.remaining = entry.remaining.saturating_sub(1);
        }
    }
}

impl Iterator for FrameSets {
    type Item = Result<FrameSet>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(set) = self.ready() {
                return Some(Ok(set));
            }
            if self.input_done {
                // Sets whose frames never came (the file changed since the plan): yield them
                // with what arrived, unless complete sets are required.
                while let Some((&index, _)) = self.pending.iter().next() {
                    let Some(mut p) = self.pending.remove(&index) else {
                        break;
                    };
                    self.next = index + 1;
                    for name in self.plan.sets[index].members.keys() {
                        if !p.set.frames.contains_key(name) {
                            p.set.missing.push(name.clone());
                        }
                    }
                    if p.set.missing.is_empty() || !self.require_complete {
                        return Some(Ok(p.set));
                    }
                }
                return self.trailing.take().map(Err);
            }
            match self.frames.next() {
                Some(Ok(frame)) => self.accept(frame),
                Some(Err(e)) => {
                    self.trailing = Some(e);
                    self.input_done = true;
                }
                None => self.input_done = true,
            }
        }
    }
}

impl std::iter::FusedIterator for FrameSets {}

impl Take {
    /// Groups the frames into synchronised sets (see [`plan_sync`] for the rule), in two passes:
    /// the first reads only message headers to plan, the second streams the frames and yields
    /// each set once its members are read. For a truncated file the plan covers the readable
    /// frames and the iterator ends with the [`CaptureError::Truncated`] error; other damage
    /// found by the first pass is an error here.
    pub fn frame_sets(&self, options: &SyncOptions) -> Result<FrameSets> {
        Ok(FrameSets {
            frames: self.frames(),
            plan: self.sync_plan(options)?,
            ordinals: BTreeMap::new(),
            pending: BTreeMap::new(),
            next: 0,
            require_complete: options.require_complete,
            trailing: None,
            input_done: false,
        })
    }

    /// The plan [`Self::frame_sets`] follows, without reading a frame.
    pub fn sync_plan(&self, options: &SyncOptions) -> Result<SyncPlan> {
        self.plan_from(&self.frame_headers()?, options)
    }

    /// The plan of [`Self::sync_plan`] from the take's frame headers.
    fn plan_from(&self, headers: &[StreamFrameHeaders], options: &SyncOptions) -> Result<SyncPlan> {
        let reference = match &options.reference {
            Some(r) => {
                self.stream(r)?;
                r.clone()
            }
            None => self
                .streams()
                .iter()
                .find(|s| s.kind == StreamKind::Depth)
                .or_else(|| self.streams().first())
                .map(|s| s.name.clone())
                .ok_or_else(|| self.unknown_stream("<reference>"))?,
        };
        plan_sync(headers, &reference, options.tolerance_ns)
    }

    /// Frame set `index` of the plan, the set [`Self::frame_sets`] yields with that index
    /// (incomplete or not: `require_complete` is not applied), read without the frames before
    /// it: through the chunk index, where the take has a summary, only the chunks holding its
    /// frames are decompressed. A take without one is streamed up to the set.
    pub fn frame_set(&self, options: &SyncOptions, index: usize) -> Result<FrameSet> {
        let headers = self.frame_headers()?;
        let plan = self.plan_from(&headers, options)?;
        let Some(planned) = plan.sets.get(index) else {
            return Err(CaptureError::invalid(format!(
                "{}: no frame set {index}, the take has {} frame sets",
                self.path().display(),
                plan.sets.len()
            )));
        };
        let wanted: Vec<(String, u64, u32)> = planned
            .members
            .iter()
            .filter_map(|(stream, &fi)| {
                let (_, frames) = headers.iter().find(|(n, _)| n == stream)?;
                let &(t, sequence) = frames.get(fi)?;
                Some((stream.clone(), t, sequence))
            })
            .collect();
        if wanted.len() == planned.members.len()
            && let Some(frames) = self.frames_by_index(&wanted)?
        {
            return Ok(FrameSet {
                index,
                reference_timestamp_ns: planned.reference_timestamp_ns,
                frames: frames.into_iter().map(|f| (f.stream.clone(), f)).collect(),
                missing: planned.missing.clone(),
            });
        }
        let options = SyncOptions {
            require_complete: false,
            ..options.clone()
        };
        for set in self.frame_sets(&options)? {
            let set = set?;
            if set.index == index {
                return Ok(set);
            }
        }
        Err(CaptureError::corrupt(
            self.path(),
            format!("frame set {index} is planned but its frames were not read"),
        ))
    }

    /// `(timestamp_ns, sequence)` of every readable frame per stream, in rig order, from a scan
    /// of the message headers (no image is decoded). The scan decompresses the whole file, so
    /// it runs once per opened take: later calls (and [`Self::frame_sets`]) return what it read.
    pub fn frame_headers(&self) -> Result<Vec<StreamFrameHeaders>> {
        if let Some(headers) = self.frame_headers.get() {
            return Ok(headers.clone());
        }
        let scanned = scan::scan(
            self.path(),
            ScanOptions {
                frame_headers: true,
                first_frames: false,
                statics: false,
                stop: StopAt::End,
            },
        )?;
        if let Some(d @ Damage::Corrupt(_)) = scanned.damage {
            return Err(d.into_error(self.path(), scanned.frames));
        }
        let mut by_stream = scanned.frame_headers;
        let headers: Vec<StreamFrameHeaders> = self
            .streams()
            .iter()
            .map(|s| {
                (
                    s.name.clone(),
                    by_stream.remove(&s.name).unwrap_or_default(),
                )
            })
            .collect();
        Ok(self.frame_headers.get_or_init(|| headers).clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stream(name: &str, frames: &[(u64, u32)]) -> StreamFrameHeaders {
        (name.to_owned(), frames.to_vec())
    }

    const MS: u64 = 1_000_000;

    #[test]
    fn median_and_dropped() {
        assert_eq!(median_period_ns(&[0, 10, 20, 40]), Some(10));
        assert_eq!(median_period_ns(&[0, 10, 30, 60]), Some(20));
        assert_eq!(median_period_ns(&[5]), None);
        // Sequence gaps.
        assert_eq!(count_dropped(&[(0, 1), (1, 2), (2, 5), (3, 6)]), 2);
        // Sequence restarts count as no gap.
        assert_eq!(count_dropped(&[(0, 7), (1, 8), (2, 1), (3, 2)]), 0);
        // Without sequence: timestamp gaps > 1.5 periods.
        let t = [(0, 0), (33, 0), (66, 0), (133, 0), (166, 0), (199, 0)];
        assert_eq!(count_dropped(&t), 1);
        let t = [(0, 0), (10, 0), (20, 0), (30, 0), (70, 0), (80, 0)];
        assert_eq!(count_dropped(&t), 3);
        assert_eq!(count_dropped(&[]), 0);
    }

    #[test]
    fn pairs_with_jitter_and_offset() {
        // 30 fps reference, a colour stream offset by +4 ms with ±1 ms jitter, another offset
        // by -6 ms.
        let p = 33 * MS;
        let depth: Vec<(u64, u32)> = (0..10).map(|i| (1_000 * MS + i * p, i as u32)).collect();
        let c0: Vec<(u64, u32)> = (0..10)
            .map(|i| {
                let jitter = if i % 2 == 0 { MS } else { 0 };
                (1_000 * MS + i * p + 4 * MS - jitter, 100 + i as u32)
            })
            .collect();
        let c1: Vec<(u64, u32)> = (0..10)
            .map(|i| (1_000 * MS + i * p - 6 * MS, i as u32))
            .collect();
        let plan = plan_sync(
            &[
                stream("depth", &depth),
                stream("c0", &c0),
                stream("c1", &c1),
            ],
            "depth",
            None,
        )
        .unwrap();
        assert_eq!(plan.report.reference_period_ns, Some(p));
        assert_eq!(plan.report.tolerance_ns, p * 45 / 100);
        assert_eq!(plan.sets.len(), 10);
        for (i, set) in plan.sets.iter().enumerate() {
            assert!(set.missing.is_empty(), "{set:?}");
            assert_eq!(set.members["c0"], i);
            assert_eq!(set.members["c1"], i);
        }
        assert_eq!(plan.report.complete_sets, 10);
        assert_eq!(plan.report.sets_missing, 0);
        assert_eq!(plan.report.streams["c0"].paired, 10);
        assert_eq!(plan.report.streams["c0"].dropped, 0);
    }

    #[test]
    fn dropped_frame_is_not_replaced_by_its_neighbour() {
        let p = 33 * MS;
        let depth: Vec<(u64, u32)> = (0..6).map(|i| (i * p, i as u32)).collect();
        // The colour stream drops frame 2 (sequence 2), and runs 14 ms late: with a generous
        // tolerance its frame 3 would be within reach of reference frame 2.
        let color: Vec<(u64, u32)> = [0u64, 1, 3, 4, 5]
            .iter()
            .map(|&i| (i * p + 14 * MS, i as u32))
            .collect();
        for tolerance in [None, Some(30 * MS)] {
            let plan = plan_sync(
                &[stream("depth", &depth), stream("color", &color)],
                "depth",
                tolerance,
            )
            .unwrap();
            let pairs: Vec<Option<usize>> = plan
                .sets
                .iter()
                .map(|s| s.members.get("color").copied())
                .collect();
            assert_eq!(
                pairs,
                vec![Some(0), Some(1), None, Some(2), Some(3), Some(4)],
                "tolerance {tolerance:?}"
            );
            assert_eq!(plan.sets[2].missing, vec!["color".to_owned()]);
            let r = &plan.report;
            assert_eq!(r.sets, 6);
            assert_eq!(r.complete_sets, 5);
            assert_eq!(r.sets_missing, 1);
            assert_eq!(r.streams["color"].dropped, 1);
            assert_eq!(r.streams["color"].paired, 5);
            assert_eq!(r.streams["color"].unpaired, 0);
            assert_eq!(r.streams["depth"].paired, 5);
            assert_eq!(r.streams["depth"].unpaired, 1);
            assert_eq!(
                plan.assignment["color"],
                vec![Some(0), Some(1), Some(3), Some(4), Some(5)]
            );
        }
    }

    #[test]
    fn out_of_tolerance_and_extra_frames_stay_unpaired() {
        let p = 33 * MS;
        let depth: Vec<(u64, u32)> = (0..4).map(|i| (i * p, i as u32)).collect();
        // Frame 1 is 20 ms off (beyond 0.45 * 33 = 14.85 ms); an extra frame sits between 2
        // and 3 (a 60 fps burst) and must not steal a set.
        let color = vec![
            (0, 0),
            (p + 20 * MS, 1),
            (2 * p + MS, 2),
            (2 * p + 17 * MS, 3),
            (3 * p, 4),
        ];
        let plan = plan_sync(&[stream("d", &depth), stream("c", &color)], "d", None).unwrap();
        let pairs: Vec<Option<usize>> = plan
            .sets
            .iter()
            .map(|s| s.members.get("c").copied())
            .collect();
        assert_eq!(pairs, vec![Some(0), None, Some(2), Some(4)]);
        assert_eq!(plan.report.streams["c"].paired, 3);
        assert_eq!(plan.report.streams["c"].unpaired, 2);
        assert_eq!(
            plan.assignment["c"],
            vec![Some(0), None, Some(2), None, Some(3)]
        );
    }

    #[test]
    fn empty_stream_and_unknown_reference() {
        let depth: Vec<(u64, u32)> = (0..3).map(|i| (i * 10, i as u32)).collect();
        let plan = plan_sync(&[stream("d", &depth), stream("c", &[])], "d", None).unwrap();
        assert!(plan.sets.iter().all(|s| s.missing == vec!["c".to_owned()]));
        assert_eq!(plan.report.sets_missing, 3);
        assert!(plan_sync(&[stream("d", &depth)], "x", None).is_err());
        // A single reference frame pairs with the nearest frame at any distance.
        let plan = plan_sync(
            &[
                stream("d", &[(100, 0)]),
                stream("c", &[(5_000, 0), (9_000, 1)]),
            ],
            "d",
            None,
        )
        .unwrap();
        assert_eq!(plan.sets[0].members["c"], 0);
    }
}
