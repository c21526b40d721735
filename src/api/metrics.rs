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
    /// Valve commands given to the controller's webhook, by outcome.
    valve_webhook: [AtomicU64; WEBHOOK_OUTCOMES.len()],
    /// Stream decisions: arrival of the samples that completed them to the decision sent, by
    /// transport.
    decision_latency: Mutex<[Fine; TRANSPORTS.len()]>,
    /// The broker entrance's connection and publishing counts.
    mqtt: [AtomicU64; MQTT_EVENTS.len()],
}

/// What the broker entrance counts: connections made, connections lost or refused (of which
/// `tls_errors` for a TLS cause: unknown CA, name mismatch, certificate required), messages
/// not published because the client's queue was full.
const MQTT_EVENTS: [&str; 4] = [
    "connected",
    "connection_errors",
    "tls_errors",
    "dropped_out",
];

/// What became of a valve command given to the webhook (`retried` counts attempts after a
/// command's first).
const WEBHOOK_OUTCOMES: [&str; 4] = ["delivered", "failed", "dropped", "retried"];
/// The live entrances.
pub const TRANSPORTS: [&str; 2] = ["ws", "mqtt"];
/// Decision latency bucket bounds (s): finer than the requests', around the few milliseconds
/// a live decision takes.
const DECISION_BUCKETS: [f64; 14] = [
    0.00005, 0.0001, 0.0002, 0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.02, 0.05, 0.1, 1.0,
];

#[derive(Default)]
struct Fine {
    counts: [u64; DECISION_BUCKETS.len()],
    sum: f64,
    count: u64,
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

    /// Counts a valve command's webhook outcome (`delivered`, `failed`, `dropped`) or one
    /// retry (`retried`).
    pub fn valve_webhook(&self, outcome: &str) {
        if let Some(i) = WEBHOOK_OUTCOMES.iter().position(|k| *k == outcome) {
            self.valve_webhook[i].fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Counts a broker entrance event (`connected`, `connection_errors`, `dropped_out`).
    pub fn mqtt(&self, event: &str) {
        if let Some(i) = MQTT_EVENTS.iter().position(|k| *k == event) {
            self.mqtt[i].fetch_add(1, Ordering::Relaxed);
        }
    }

    /// The count of a broker entrance event.
    pub fn mqtt_count(&self, event: &str) -> u64 {
        MQTT_EVENTS
            .iter()
            .position(|k| *k == event)
            .map_or(0, |i| self.mqtt[i].load(Ordering::Relaxed))
    }

    /// The count of a webhook outcome (as [`Metrics::valve_webhook`] names them).
    pub fn valve_webhook_count(&self, outcome: &str) -> u64 {
        WEBHOOK_OUTCOMES
            .iter()
            .position(|k| *k == outcome)
            .map_or(0, |i| self.valve_webhook[i].load(Ordering::Relaxed))
    }

    /// Records one stream decision's latency over `transport` (`ws` or `mqtt`): from the
    /// arrival of the block holding its sample to the decision handed to the transport.
    pub fn decision_latency(&self, transport: &str, seconds: f64) {
        let Some(t) = TRANSPORTS.iter().position(|k| *k == transport) else {
            return;
        };
        let mut g = self
            .decision_latency
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        let h = &mut g[t];
        for (i, b) in DECISION_BUCKETS.iter().enumerate() {
            if seconds <= *b {
                h.counts[i] += 1;
            }
        }
        h.sum += seconds;
        h.count += 1;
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
        self.render_live(&mut s);
        s
    }

    /// The live entrances' metrics: the webhook's outcomes and the decision latency.
    fn render_live(&self, s: &mut String) {
        let _ = writeln!(
            s,
            "# HELP impactometer_valve_webhook_total Valve commands POSTed to the controller's webhook, by outcome (retried: attempts after the first)."
        );
        let _ = writeln!(s, "# TYPE impactometer_valve_webhook_total counter");
        for (k, n) in WEBHOOK_OUTCOMES.iter().zip(&self.valve_webhook) {
            let _ = writeln!(
                s,
                "impactometer_valve_webhook_total{{outcome=\"{k}\"}} {}",
                n.load(Ordering::Relaxed)
            );
        }
        let _ = writeln!(
            s,
            "# HELP impactometer_mqtt_events_total The broker entrance: connections made, connections lost or refused (tls_errors: of which TLS was the cause), messages dropped because the client's queue was full."
        );
        let _ = writeln!(s, "# TYPE impactometer_mqtt_events_total counter");
        for (k, n) in MQTT_EVENTS.iter().zip(&self.mqtt) {
            let _ = writeln!(
                s,
                "impactometer_mqtt_events_total{{event=\"{k}\"}} {}",
                n.load(Ordering::Relaxed)
            );
        }
        let name = "impactometer_stream_decision_latency_seconds";
        let _ = writeln!(s, "# HELP {name} From the arrival of the samples that complete a stream's decision to the decision handed to the transport, by transport.");
        let _ = writeln!(s, "# TYPE {name} histogram");
        let g = self
            .decision_latency
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        for (t, h) in TRANSPORTS.iter().zip(g.iter()) {
            for (i, b) in DECISION_BUCKETS.iter().enumerate() {
                let _ = writeln!(
                    s,
                    "{name}_bucket{{transport=\"{t}\",le=\"{b}\"}} {}",
                    h.counts[i]
                );
            }
            let _ = writeln!(
                s,
                "{name}_bucket{{transport=\"{t}\",le=\"+Inf\"}} {}",
                h.count
            );
            let _ = writeln!(s, "{name}_sum{{transport=\"{t}\"}} {}", h.sum);
            let _ = writeln!(s, "{name}_count{{transport=\"{t}\"}} {}", h.count);
        }
    }
}
