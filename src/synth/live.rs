//! A live synthetic stream: LiDAR scans and camera images as separate events at their own
//! rates with timestamps, paced to the sensor clock or as fast as possible. This is what the
//! ingest stage plays; tests use the unpaced mode.

use super::world::{SynthFrame, World};
use image::RgbImage;
use ipc_schemas::PointXYZI;
use std::time::{Duration, Instant};

/// One sensor event.
#[derive(Debug, Clone)]
pub enum SensorEvent {
    Scan { seq: u64, stamp_ns: i64, points: Vec<PointXYZI> },
    Image { seq: u64, stamp_ns: i64, image: RgbImage },
}

impl SensorEvent {
    pub fn stamp_ns(&self) -> i64 {
        match self {
            SensorEvent::Scan { stamp_ns, .. } | SensorEvent::Image { stamp_ns, .. } => *stamp_ns,
        }
    }
}

/// Pacing of a live stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pacing {
    /// Events are released when the wall clock reaches their stamp (sensor rate).
    SensorRate,
    /// Events come as fast as they can be generated (stamps still on the sensor clock).
    AsFastAsPossible,
}

/// An endless (or `limit_s`-long) interleaved stream of scans at the rig's LiDAR rate and
/// images at `camera_hz` (10-30 Hz), ordered by stamp.
pub struct LiveStream {
    world: World,
    camera_hz: f32,
    pacing: Pacing,
    start: Option<Instant>,
    next_scan: u64,
    next_image: u64,
    limit_ns: Option<i64>,
    frame: SynthFrame,
}

impl LiveStream {
    pub fn new(world: World, camera_hz: f32, pacing: Pacing, limit_s: Option<f64>) -> Self {
        Self {
            world,
            camera_hz: camera_hz.clamp(1.0, 120.0),
            pacing,
            start: None,
            next_scan: 0,
            next_image: 0,
            limit_ns: limit_s.map(|s| (s * 1e9) as i64),
            frame: SynthFrame::default(),
        }
    }

    fn scan_stamp(&self, seq: u64) -> i64 {
        (seq as f64 / f64::from(self.world.rig.rate_hz) * 1e9).round() as i64
    }

    fn image_stamp(&self, seq: u64) -> i64 {
        (seq as f64 / f64::from(self.camera_hz) * 1e9).round() as i64
            + (f64::from(self.world.rig.time_offset_s) * 1e9) as i64
    }
}

impl Iterator for LiveStream {
    type Item = SensorEvent;

    fn next(&mut self) -> Option<SensorEvent> {
        let (ts, ti) = (self.scan_stamp(self.next_scan), self.image_stamp(self.next_image));
        let stamp = ts.min(ti);
        if self.limit_ns.is_some_and(|l| stamp >= l) {
            return None;
        }
        let start = *self.start.get_or_insert_with(Instant::now);
        if self.pacing == Pacing::SensorRate {
            let due = start + Duration::from_nanos(stamp.max(0) as u64);
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        if ts <= ti {
            let seq = self.next_scan;
            self.next_scan += 1;
            // Frame index = scan seq; the world renders the camera too, which an image
            // event at another rate re-renders at its own time below.
            self.world.sweep_only(seq as usize, &mut self.frame);
            Some(SensorEvent::Scan { seq, stamp_ns: ts, points: self.frame.points.clone() })
        } else {
            let seq = self.next_image;
            self.next_image += 1;
            self.world.render_at_time(ti as f32 / 1e9, &mut self.frame);
            Some(SensorEvent::Image { seq, stamp_ns: ti, image: self.frame.image.clone() })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::rig_preset;

    /// Scans at 10 Hz and images at 20 Hz interleave in stamp order; the limit ends the stream.
    #[test]
    fn events_interleave_by_stamp_at_their_rates() {
        let mut rig = rig_preset("kitti-left").unwrap();
        rig.camera = crate::geometry::PinholeCamera::new(64, 32, 40.0, 40.0, 32.0, 16.0);
        let stream = LiveStream::new(World::new(rig, 1), 20.0, Pacing::AsFastAsPossible, Some(0.5));
        let events: Vec<SensorEvent> = stream.collect();
        let scans = events.iter().filter(|e| matches!(e, SensorEvent::Scan { .. })).count();
        let images = events.iter().filter(|e| matches!(e, SensorEvent::Image { .. })).count();
        assert_eq!((scans, images), (5, 10));
        assert!(events.windows(2).all(|w| w[0].stamp_ns() <= w[1].stamp_ns()));
        if let SensorEvent::Scan { points, .. } = &events[0] {
            assert!(points.len() > 100_000);
        }
    }
}
