//! What a compute engine did, counted as it did it: renders, kernel launches and the bytes
//! that crossed between host and device. The eval job records them per detection
//! (`routes.jsonl`) and per scene (`stats.json`), on every backend (the CPU reference counts
//! its renders; it has no launches or transfers).

use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};

/// A snapshot of an engine's counters, or the difference of two.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeviceCounts {
    /// Views rendered (a batch of views counts each of them).
    pub renders: u64,
    /// Backward passes.
    pub backwards: u64,
    /// Kernel launches (0 on the CPU reference).
    pub launches: u64,
    /// Buffers created from host data, and their bytes.
    pub uploads: u64,
    pub upload_bytes: u64,
    /// Device-to-host reads (each one waits for the queue), and their bytes.
    pub reads: u64,
    pub read_bytes: u64,
}

impl DeviceCounts {
    /// What was counted after `earlier` was taken (counters only grow; a later snapshot
    /// minus an earlier one of the same engine).
    pub fn since(&self, earlier: &DeviceCounts) -> DeviceCounts {
        DeviceCounts {
            renders: self.renders.saturating_sub(earlier.renders),
            backwards: self.backwards.saturating_sub(earlier.backwards),
            launches: self.launches.saturating_sub(earlier.launches),
            uploads: self.uploads.saturating_sub(earlier.uploads),
            upload_bytes: self.upload_bytes.saturating_sub(earlier.upload_bytes),
            reads: self.reads.saturating_sub(earlier.reads),
            read_bytes: self.read_bytes.saturating_sub(earlier.read_bytes),
        }
    }

    /// The sum of two counts (a scene's total over its detections).
    pub fn add(&mut self, other: &DeviceCounts) {
        self.renders += other.renders;
        self.backwards += other.backwards;
        self.launches += other.launches;
        self.uploads += other.uploads;
        self.upload_bytes += other.upload_bytes;
        self.reads += other.reads;
        self.read_bytes += other.read_bytes;
    }
}

/// The live counters an engine increments; shared by every clone of its device context.
#[derive(Debug, Default)]
pub struct Counters {
    renders: AtomicU64,
    backwards: AtomicU64,
    launches: AtomicU64,
    uploads: AtomicU64,
    upload_bytes: AtomicU64,
    reads: AtomicU64,
    read_bytes: AtomicU64,
}

impl Counters {
    pub fn render(&self) {
        self.renders.fetch_add(1, Ordering::Relaxed);
    }

    pub fn backward(&self) {
        self.backwards.fetch_add(1, Ordering::Relaxed);
    }

    pub fn launch(&self) {
        self.launches.fetch_add(1, Ordering::Relaxed);
    }

    pub fn upload(&self, bytes: usize) {
        self.uploads.fetch_add(1, Ordering::Relaxed);
        self.upload_bytes.fetch_add(bytes as u64, Ordering::Relaxed);
    }

    pub fn read(&self, bytes: usize) {
        self.reads.fetch_add(1, Ordering::Relaxed);
        self.read_bytes.fetch_add(bytes as u64, Ordering::Relaxed);
    }

    pub fn snapshot(&self) -> DeviceCounts {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        DeviceCounts {
            renders: get(&self.renders),
            backwards: get(&self.backwards),
            launches: get(&self.launches),
            uploads: get(&self.uploads),
            upload_bytes: get(&self.upload_bytes),
            reads: get(&self.reads),
            read_bytes: get(&self.read_bytes),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_difference_counts_only_what_happened_between_the_snapshots() {
        let c = Counters::default();
        c.render();
        c.upload(100);
        let before = c.snapshot();
        c.render();
        c.launch();
        c.launch();
        c.read(12);
        c.upload(8);
        c.backward();
        let d = c.snapshot().since(&before);
        assert_eq!(
            d,
            DeviceCounts {
                renders: 1,
                backwards: 1,
                launches: 2,
                uploads: 1,
                upload_bytes: 8,
                reads: 1,
                read_bytes: 12,
            }
        );
        let mut total = before;
        total.add(&d);
        assert_eq!(total, c.snapshot());
    }
}
