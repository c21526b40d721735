//! Prometheus text-format metrics: request counts and latency histograms per route,
//! identifications per method, maps loaded.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

/// Latency histogram bucket bounds (s).
const BUCKETS: [f64; 14] = [
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 5.0,
];

#[derive(Default)]
struct Histogram {
    counts: [u64; BUCKETS.len()],
    sum: f64,
    count: u64,
}

#[derive(Default)]
struct Inner {
    requests: BTreeMap<(String, String, u16), u64>,
    latency: BTreeMap<String, Histogram>,
}

/// The server's metrics registry.
#[derive(Default)]
pub struct Metrics {
    inner: Mutex<Inner>,
    identify_response_map: AtomicU64,
    identify_peak_to_peak: AtomicU64,
    maps_loaded: AtomicU64,
    map_errors: AtomicU64,
    /// Requests shed with 503, by budget (a fixed set of labels).
    shed: [AtomicU64; SHED_KINDS.len()],
    /// Computations cancelled, by reason.
    cancelled: [AtomicU64; CANCEL_REASONS.len()],
    /// Inbox files by outcome.
    inbox_files: [AtomicU64; INBOX_OUTCOMES.len()],
    /// Impacts identified from inbox files.
    inbox_impacts: AtomicU64,
}

/// What became of an inbox file.
const INBOX_OUTCOMES: [&str; 2] = ["done", "failed"];

/// Budgets whose exhaustion sheds a request.
const SHED_KINDS: [&str; 4] = ["identify", "heavy", "body", "stream"];
/// Why a computation was cancelled.
const CANCEL_REASONS: [&str; 2] = ["timeout", "shutdown"];

impl Metrics {
    /// Records one finished request.
    pub fn observe(&self, route: &str, method: &str, status: u16, seconds: f64) {
        let mut g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        *g.requests
            .entry((route.to_string(), method.to_string(), status))
            .or_default() += 1;
        let h = g.latency.entry(route.to_string()).or_default();
        for (i, b) in BUCKETS.iter().enumerate() {
            if seconds <= *b {
                h.counts[i] += 1;
            }
        }
        h.sum += seconds;
        h.count += 1;
    }

    /// Counts one identification by method.
    pub fn identified(&self, method: crate::identify::Method) {
        match method {
            crate::identify::Method::PeakToPeak => &self.identify_peak_to_peak,
            _ => &self.identify_response_map,
        }
        .fetch_add(1, Ordering::Relaxed);
    }

    /// Counts one request shed because the `kind` budget was exhausted.
    pub fn shed(&self, kind: &str) {
        if let Some(i) = SHED_KINDS.iter().position(|k| *k == kind) {
            self.shed[i].fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Counts one computation cancelled for `reason`.
    pub fn cancelled(&self, reason: &str) {
        if let Some(i) = CANCEL_REASONS.iter().position(|k| *k == reason) {
            self.cancelled[i].fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Counts one inbox file (`done` or `failed`) and the impacts identified from it.
    pub fn inbox(&self, outcome: &str, impacts: usize) {
        if let Some(i) = INBOX_OUTCOMES.iter().position(|k| *k == outcome) {
            self.inbox_files[i].fetch_add(1, Ordering::Relaxed);
        }
        self.inbox_impacts
            .fetch_add(impacts as u64, Ordering::Relaxed);
    }

    /// Sets the number of map files that did not load at the last look at the folder.
    pub fn set_map_errors(&self, n: usize) {
        self.map_errors.store(n as u64, Ordering::Relaxed);
    }

    /// Sets the number of loaded maps.
    pub fn set_maps_loaded(&self, n: usize) {
        self.maps_loaded.store(n as u64, Ordering::Relaxed);
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        let mut s = String::new();
        let _ = writeln!(
            s,
            "# HELP impactometer_http_requests_total HTTP requests by route, method and status."
        );
        let _ = writeln!(s, "# TYPE impactometer_http_requests_total counter");
        for ((route, method, status), n) in &g.requests {
            let _ = writeln!(s, "impactometer_http_requests_total{{route=\"{route}\",method=\"{method}\",status=\"{status}\"}} {n}");
        }
        let _ = writeln!(
            s,
            "# HELP impactometer_http_request_duration_seconds Request latency by route."
        );
        let _ = writeln!(
            s,
            "# TYPE impactometer_http_request_duration_seconds histogram"
        );
        for (route, h) in &g.latency {
            for (i, b) in BUCKETS.iter().enumerate() {
                let _ = writeln!(s, "impactometer_http_request_duration_seconds_bucket{{route=\"{route}\",le=\"{b}\"}} {}", h.counts[i]);
            }
            let _ = writeln!(s, "impactometer_http_request_duration_seconds_bucket{{route=\"{route}\",le=\"+Inf\"}} {}", h.count);
            let _ = writeln!(
                s,
                "impactometer_http_request_duration_seconds_sum{{route=\"{route}\"}} {}",
                h.sum
            );
            let _ = writeln!(
                s,
                "impactometer_http_request_duration_seconds_count{{route=\"{route}\"}} {}",
                h.count
            );
        }
        let _ = writeln!(
            s,
            "# HELP impactometer_identifications_total Identifications by method."
        );
        let _ = writeln!(s, "# TYPE impactometer_identifications_total counter");
        let _ = writeln!(
            s,
            "impactometer_identifications_total{{method=\"response_map\"}} {}",
            self.identify_response_map.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            s,
            "impactometer_identifications_total{{method=\"peak_to_peak\"}} {}",
            self.identify_peak_to_peak.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            s,
            "# HELP impactometer_inbox_files_total Files of the inbox folder identified (done) or not (failed)."
        );
        let _ = writeln!(s, "# TYPE impactometer_inbox_files_total counter");
        for (k, n) in INBOX_OUTCOMES.iter().zip(&self.inbox_files) {
            let _ = writeln!(
                s,
                "impactometer_inbox_files_total{{outcome=\"{k}\"}} {}",
                n.load(Ordering::Relaxed)
            );
        }
        let _ = writeln!(
            s,
            "# HELP impactometer_inbox_impacts_total Impacts identified from inbox files."
        );
        let _ = writeln!(s, "# TYPE impactometer_inbox_impacts_total counter");
        let _ = writeln!(
            s,
            "impactometer_inbox_impacts_total {}",
            self.inbox_impacts.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            s,
            "# HELP impactometer_shed_total Requests shed with 503, by exhausted budget."
        );
        let _ = writeln!(s, "# TYPE impactometer_shed_total counter");
        for (k, n) in SHED_KINDS.iter().zip(&self.shed) {
            let _ = writeln!(
                s,
                "impactometer_shed_total{{budget=\"{k}\"}} {}",
                n.load(Ordering::Relaxed)
            );
        }
        let _ = writeln!(
            s,
            "# HELP impactometer_cancelled_total Computations cancelled, by reason."
        );
        let _ = writeln!(s, "# TYPE impactometer_cancelled_total counter");
        for (k, n) in CANCEL_REASONS.iter().zip(&self.cancelled) {
            let _ = writeln!(
                s,
                "impactometer_cancelled_total{{reason=\"{k}\"}} {}",
                n.load(Ordering::Relaxed)
            );
        }
        let _ = writeln!(
            s,
            "# HELP impactometer_map_file_errors Map files in the folder that did not load (skipped)."
        );
        let _ = writeln!(s, "# TYPE impactometer_map_file_errors gauge");
        let _ = writeln!(
            s,
            "impactometer_map_file_errors {}",
            self.map_errors.load(Ordering::Relaxed)
        );
        let _ = writeln!(s, "# HELP impactometer_maps_loaded Response maps loaded.");
        let _ = writeln!(s, "# TYPE impactometer_maps_loaded gauge");
        let _ = writeln!(
            s,
            "impactometer_maps_loaded {}",
            self.maps_loaded.load(Ordering::Relaxed)
        );
        s
    }
}
