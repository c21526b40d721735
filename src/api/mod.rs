//! The HTTP service: an axum router over the library, thin by design. Handlers validate,
//! hand the numerics to the blocking pool behind a semaphore, and turn every error into RFC
//! 9457 problem+json.
//!
//! - [`app`] builds the router (tests call it directly or serve it on `127.0.0.1:0`);
//! - [`run`] serves it on a listener until the shutdown future resolves, finishing in-flight
//!   requests (graceful shutdown);
//! - [`openapi`] is the OpenAPI 3.1 document (committed at `openapi/openapi.json`).

pub mod asyncapi;
pub mod background;
pub mod error;
pub mod handlers;
pub mod impacts;
pub mod inbox;
pub mod maps_dir;
pub mod memory;
pub mod metrics;
pub mod mqtt;
pub mod request;
pub mod serve;
pub mod stream;
pub mod tls;
pub mod valve_webhook;
pub mod web;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{MatchedPath, Request};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use tokio::sync::{watch, Semaphore};
use tower::ServiceBuilder;
use tower_http::request_id::{
    MakeRequestId, PropagateRequestIdLayer, RequestId, SetRequestIdLayer,
};

use crate::cancel::{self, Cancel};
use crate::maps::MapFile;
use crate::service::{Limits, Service};
use error::{ApiError, BodyLimit};
use metrics::Metrics;
use serve::wait_true;
pub use serve::{run, run_with, shutdown_signal};

/// Limits and settings of the service.
#[derive(Debug, Clone)]
pub struct Config {
    /// Largest request body (bytes).
    pub body_limit_bytes: usize,
    /// Bytes of request bodies held in memory at once, over all requests. A body is charged
    /// as its bytes arrive (not as declared); one that finds no room within `queue_timeout`
    /// is answered 503. A quarter of it is kept for `POST /v1/identify`: uploads to other
    /// routes cannot take that share.
    pub body_budget_bytes: usize,
    /// A body that sends nothing for this long is answered 408 and gives its room back.
    pub body_idle_timeout: Duration,
    /// Time limit of one request, compute included.
    pub request_timeout: Duration,
    /// Concurrent simulations, strategy optimisations and map builds (the heavy work).
    pub compute_slots: usize,
    /// Concurrent identifications (HTTP and streams): a budget of their own, so heavy work
    /// never starves them.
    pub identify_slots: usize,
    /// Concurrent reads of the impact record (listing, export, one record, re-identification
    /// of recorded impacts): a budget apart from the identification's, so no reader of the
    /// record can starve an identification.
    pub record_slots: usize,
    /// How long a request may wait for a slot (or for body room) before it is shed with 503.
    pub queue_timeout: Duration,
    /// Requests in flight before new ones are shed with 503.
    pub max_in_flight: usize,
    /// Open connections; one more is answered 503 and closed.
    pub max_connections: usize,
    /// A connection must send a whole request head within this time, including the wait for
    /// the next request on a kept-alive connection; else it is closed.
    pub header_read_timeout: Duration,
    /// Concurrent WebSocket streams; one more is answered 503.
    pub max_streams: usize,
    /// API key for the mutating endpoints (`POST /v1/maps`); none = open.
    pub api_key: Option<String>,
    /// On shutdown, computations in flight may finish within this time; then they are
    /// cancelled (and answered 503), so a stopping server frees its cores in bounded time.
    pub shutdown_grace: Duration,
    /// The library door's caps (simulations, map builds, streams).
    pub limits: Limits,
    /// How often the maps folder is looked at (`None`: never after startup).
    pub maps_watch: Option<Duration>,
}

impl Default for Config {
    fn default() -> Self {
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(2);
        let heavy = cores.saturating_sub(1).max(1);
        Config {
            body_limit_bytes: 32 * 1024 * 1024,
            body_budget_bytes: 256 * 1024 * 1024,
            body_idle_timeout: Duration::from_secs(5),
            request_timeout: Duration::from_secs(30),
            compute_slots: heavy,
            identify_slots: 2 * cores,
            record_slots: 1,
            queue_timeout: Duration::from_secs(2),
            max_in_flight: 1024,
            max_connections: 1024,
            header_read_timeout: Duration::from_secs(10),
            max_streams: 128,
            api_key: None,
            shutdown_grace: Duration::from_secs(10),
            maps_watch: Some(Duration::from_secs(2)),
            limits: Limits {
                build_threads: heavy,
                ..Limits::default()
            },
        }
    }
}

/// Which compute budget a piece of work draws on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Work {
    /// An identification (HTTP or stream).
    Identify,
    /// A simulation, strategy optimisation or map build.
    Heavy,
    /// A read of the impact record, or a re-identification of recorded impacts.
    Record,
}

/// Shared state of the service: the library door plus the HTTP side's budgets.
pub struct AppState {
    /// The library door every handler calls.
    pub service: Service,
    /// Limits.
    pub config: Config,
    /// Metrics registry.
    pub metrics: Metrics,
    identify_slots: Arc<Semaphore>,
    heavy_slots: Arc<Semaphore>,
    record_slots: Arc<Semaphore>,
    streams: Arc<Semaphore>,
    body_budget: Arc<Semaphore>,
    /// The identification's share of the body budget.
    body_reserve: Arc<Semaphore>,
    shutdown: watch::Sender<bool>,
    build_pool: Option<rayon::ThreadPool>,
    /// The lowered-priority threads of everything but identification.
    background: background::Background,
    /// The maps folder, when the server has one.
    pub maps_dir: Option<maps_dir::MapsDir>,
    /// Maps built over HTTP and held in memory only (no folder): deletable.
    pub built_in_memory: std::sync::Mutex<std::collections::BTreeSet<String>>,
    /// Served again when the folder's map of the same id goes away (the embedded reference).
    fallback_maps: std::sync::Mutex<Vec<Arc<MapFile>>>,
    /// The impact record, when the server keeps one.
    records: std::sync::OnceLock<Arc<crate::record::writer::Records>>,
    /// API requests in flight (the record's writer gives way while there are any).
    in_flight: Arc<std::sync::atomic::AtomicUsize>,
    /// Where valve commands are POSTed, when the server has a controller's URL.
    valve_webhook: std::sync::OnceLock<valve_webhook::Webhook>,
}

/// Body bytes are budgeted in KiB permits.
const BUDGET_UNIT: usize = 1024;

impl AppState {
    /// State over the given maps; the first is the default unless one is named `reference`.
    pub fn new(maps: Vec<MapFile>, config: Config) -> Arc<AppState> {
        Self::with_strategy(maps, None, config)
    }

    /// State over the given maps and strategy map, maps held in memory only.
    pub fn with_strategy(
        maps: Vec<MapFile>,
        strategy: Option<crate::strategy::map::StrategyMap>,
        config: Config,
    ) -> Arc<AppState> {
        Self::with_store(maps, strategy.into_iter().collect(), config, None)
    }

    /// State over the given maps and strategy maps (one per rig), with the maps folder they
    /// came from (see [`maps_dir::MapsDir::open`]): maps built over HTTP are written into it,
    /// and it is watched for maps other processes add, change or remove.
    pub fn with_store(
        maps: Vec<MapFile>,
        strategies: Vec<crate::strategy::map::StrategyMap>,
        config: Config,
        store: Option<maps_dir::MapsDir>,
    ) -> Arc<AppState> {
        let metrics = Metrics::default();
        metrics.set_maps_loaded(maps.len());
        let service = Service::with_strategy_maps(maps, strategies, config.limits);
        let build_pool = rayon::ThreadPoolBuilder::new()
            .num_threads(config.limits.build_threads.max(1))
            .thread_name(|i| format!("map-build-{i}"))
            .start_handler(|_| crate::priority::lower_this_thread(crate::priority::BACKGROUND_NICE))
            .build()
            .ok();
        let background = background::Background::new(
            config.compute_slots.max(1) + config.record_slots.max(1),
            crate::priority::BACKGROUND_NICE,
        )
        .expect("the background threads start");
        let budget_units =
            (config.body_budget_bytes / BUDGET_UNIT).clamp(4, Semaphore::MAX_PERMITS);
        let reserve_units = budget_units / 4;
        Arc::new(AppState {
            service,
            metrics,
            identify_slots: Arc::new(Semaphore::new(config.identify_slots.max(1))),
            heavy_slots: Arc::new(Semaphore::new(config.compute_slots.max(1))),
            record_slots: Arc::new(Semaphore::new(config.record_slots.max(1))),
            streams: Arc::new(Semaphore::new(config.max_streams.max(1))),
            body_budget: Arc::new(Semaphore::new(budget_units - reserve_units)),
            body_reserve: Arc::new(Semaphore::new(reserve_units)),
            shutdown: watch::channel(false).0,
            build_pool,
            background,
            maps_dir: store,
            built_in_memory: Default::default(),
            fallback_maps: Default::default(),
            records: Default::default(),
            in_flight: Default::default(),
            valve_webhook: Default::default(),
            config,
        })
    }

    /// Keeps every identification from now on in `records` (once; a second call is ignored).
    pub fn attach_records(&self, records: Arc<crate::record::writer::Records>) {
        let sink: Arc<dyn crate::service::RecordSink> = records.clone();
        // The writer gives way while requests are in flight or identifications run (a
        // stream's among them; an open stream waiting for samples is not busy).
        let (requests, ids) = (self.in_flight.clone(), self.identify_slots.clone());
        let n_ids = self.config.identify_slots.max(1);
        records.set_busy(move || {
            requests.load(Ordering::Relaxed) > 0 || ids.available_permits() < n_ids
        });
        if self.records.set(records).is_ok() {
            self.service.set_record_sink(Some(sink));
        }
    }

    /// The impact record, when the server keeps one.
    pub fn records(&self) -> Option<&Arc<crate::record::writer::Records>> {
        self.records.get()
    }

    /// Posts every valve command to `hook` from now on (once; later calls are ignored).
    pub fn attach_valve_webhook(&self, hook: valve_webhook::Webhook) {
        let _ = self.valve_webhook.set(hook);
    }

    /// The valve controller's webhook, when the server has one.
    pub fn valve_webhook(&self) -> Option<&valve_webhook::Webhook> {
        self.valve_webhook.get()
    }

    /// The map `id`, or the default one.
    pub fn map(&self, id: Option<&str>) -> Result<Arc<MapFile>, ApiError> {
        Ok(self.service.map(id)?)
    }

    /// Maps to serve again whenever the folder's map of the same id is removed (the binary's
    /// embedded reference map).
    pub fn set_fallback_maps(&self, maps: Vec<MapFile>) {
        *self.fallback_maps.lock().unwrap_or_else(|p| p.into_inner()) =
            maps.into_iter().map(Arc::new).collect();
    }

    /// Unloads map `id`; a fallback map of that id takes its place.
    pub fn unload_map(&self, id: &str) -> bool {
        let removed = self.service.remove_map(id);
        let fallback = self
            .fallback_maps
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .find(|m| m.id == id)
            .cloned();
        if let Some(m) = fallback {
            let _ = self.service.upsert_map((*m).clone());
            tracing::info!(id = %id, "the embedded map of this id is served again");
        }
        self.metrics.set_maps_loaded(self.service.map_count());
        removed
    }

    /// Tells in-flight work and open streams that the server is stopping: streams close with
    /// 1001 at once, computations are cancelled after the shutdown grace.
    pub fn begin_shutdown(&self) {
        self.shutdown.send_replace(true);
    }

    /// Resolves once [`AppState::begin_shutdown`] was called.
    pub fn stopping(&self) -> impl std::future::Future<Output = ()> + Send + 'static {
        let rx = self.shutdown.subscribe();
        wait_true(rx)
    }

    /// A stream slot, if one is free.
    pub fn try_stream_slot(&self) -> Option<tokio::sync::OwnedSemaphorePermit> {
        self.streams.clone().try_acquire_owned().ok()
    }

    /// Resolves once every open stream has closed (after [`AppState::begin_shutdown`], each
    /// sends its 1001 close frame), or after `within`: the process is not to end under them.
    pub async fn streams_closed(&self, within: Duration) {
        let all = self.config.max_streams.clamp(1, Semaphore::MAX_PERMITS) as u32;
        let _ = tokio::time::timeout(within, self.streams.acquire_many(all)).await;
    }

    /// Units of the body budget that `bytes` of a body take (rounded up).
    pub fn body_units(bytes: usize) -> usize {
        bytes.div_ceil(BUDGET_UNIT)
    }

    /// Room for `units` more of a body in the body budget ([`AppState::body_units`]): from
    /// the shared part at once if it has room, else (an identification's body) from the
    /// identification's reserve, else from the shared part within `queue_timeout` (503 after).
    pub async fn body_room(
        &self,
        units: usize,
        identification: bool,
    ) -> Result<tokio::sync::OwnedSemaphorePermit, ApiError> {
        let units = units.clamp(1, Semaphore::MAX_PERMITS) as u32;
        if let Ok(p) = self.body_budget.clone().try_acquire_many_owned(units) {
            return Ok(p);
        }
        if identification {
            if let Ok(p) = self.body_reserve.clone().try_acquire_many_owned(units) {
                return Ok(p);
            }
        }
        tokio::time::timeout(
            self.config.queue_timeout,
            self.body_budget.clone().acquire_many_owned(units),
        )
        .await
        .map_err(|_| {
            self.metrics.shed("body");
            ApiError::overloaded(
                "the server holds as many request bodies as its memory budget allows",
            )
        })?
        .map_err(|_| ApiError::internal("body budget closed"))
    }

    /// Runs `f` on the blocking pool once a slot of `work`'s budget is free (shedding with 503
    /// after the queue timeout), within the request timeout. `f` runs in a cancellation scope
    /// that is cancelled when the time is up, when the request is dropped (its client went
    /// away) or when the server shuts down, so the work stops and frees its core within
    /// [`crate::cancel::CHECK_EVERY_STEPS`] integrator steps.
    pub async fn compute<T, F>(&self, work: Work, f: F) -> Result<T, ApiError>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        let (slots, what) = match work {
            Work::Identify => (&self.identify_slots, "identification"),
            Work::Heavy => (&self.heavy_slots, "simulation, strategy and map-build"),
            Work::Record => (&self.record_slots, "impact-record"),
        };
        let permit = tokio::time::timeout(self.config.queue_timeout, slots.clone().acquire_owned())
            .await
            .map_err(|_| {
                self.metrics.shed(match work {
                    Work::Identify => "identify",
                    Work::Heavy => "heavy",
                    Work::Record => "record",
                });
                ApiError::overloaded(format!("all {what} slots are busy"))
            })?
            .map_err(|_| ApiError::internal("compute pool closed"))?;
        struct CancelOnDrop(Cancel);
        impl Drop for CancelOnDrop {
            fn drop(&mut self) {
                self.0.cancel();
            }
        }
        let token = Cancel::new();
        let _guard = CancelOnDrop(token.clone());
        let scope_token = token.clone();
        let job = move || {
            let _permit = permit;
            cancel::scope(Some(&scope_token), f)
        };
        // Identification on the blocking pool at normal priority; the rest on the
        // lowered-priority threads (background.rs).
        let task = async {
            if work == Work::Identify {
                tokio::task::spawn_blocking(job)
                    .await
                    .map_err(|e| e.to_string())
            } else {
                match self.background.run(job).await {
                    Ok(Ok(r)) => Ok(r),
                    Ok(Err(background::Panicked)) => Err("the work panicked".to_string()),
                    Err(_) => Err("the background threads stopped".to_string()),
                }
            }
        };
        let stopping = self.stopping();
        let grace = self.config.shutdown_grace;
        let stopping = async move {
            stopping.await;
            tokio::time::sleep(grace).await;
        };
        tokio::select! {
            r = task => r.map_err(|e| ApiError::internal(format!("computation failed: {e}"))),
            _ = tokio::time::sleep(self.config.request_timeout) => {
                token.cancel();
                self.metrics.cancelled("timeout");
                Err(ApiError::timeout(self.config.request_timeout.as_secs_f64()))
            }
            _ = stopping => {
                token.cancel();
                self.metrics.cancelled("shutdown");
                Err(ApiError::shutting_down())
            }
        }
    }

    /// Runs a map build on the build pool (its own threads, so a build never takes the cores
    /// of the rayon pool other work uses), in the caller's cancellation scope.
    /// A calibration (and its maps) on the map-build pool, in the request's cancellation
    /// scope.
    pub fn run_calibration(
        &self,
        req: &crate::calibrate::CalibrationRequest,
        build_maps: Option<&str>,
    ) -> Result<
        (
            crate::calibrate::CalibrationReport,
            Option<(MapFile, crate::strategy::map::StrategyMap)>,
        ),
        crate::service::ServiceError,
    > {
        let token = cancel::current();
        match &self.build_pool {
            Some(pool) => pool.install(|| {
                cancel::scope(token.as_ref(), || self.service.calibrate(req, build_maps))
            }),
            None => self.service.calibrate(req, build_maps),
        }
    }

    pub fn run_build(
        &self,
        req: crate::service::BuildMapRequest,
    ) -> Result<MapFile, crate::service::ServiceError> {
        let token = cancel::current();
        match &self.build_pool {
            Some(pool) => {
                pool.install(|| cancel::scope(token.as_ref(), || self.service.build_map(req)))
            }
            None => self.service.build_map(req),
        }
    }
}

#[derive(Clone, Default)]
struct CounterId(Arc<AtomicU64>);

impl MakeRequestId for CounterId {
    fn make_request_id<B>(&mut self, _req: &axum::http::Request<B>) -> Option<RequestId> {
        let n = self.0.fetch_add(1, Ordering::Relaxed);
        HeaderValue::from_str(&format!("{:016x}", n))
            .ok()
            .map(RequestId::new)
    }
}

/// The method as a metrics label: the known methods by name, anything else `other`, so that
/// no client can grow the label set.
pub fn method_label(m: &Method) -> &'static str {
    match *m {
        Method::GET => "GET",
        Method::POST => "POST",
        Method::PUT => "PUT",
        Method::DELETE => "DELETE",
        Method::HEAD => "HEAD",
        Method::OPTIONS => "OPTIONS",
        Method::PATCH => "PATCH",
        Method::TRACE => "TRACE",
        Method::CONNECT => "CONNECT",
        _ => "other",
    }
}

/// Checks before any body is read: a declared length over the limit (413 at once), a
/// compressed body (415), then metrics.
async fn observe(state: axum::extract::State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let method = method_label(req.method());
    let t0 = std::time::Instant::now();
    struct InFlight(Arc<std::sync::atomic::AtomicUsize>);
    impl Drop for InFlight {
        fn drop(&mut self) {
            self.0.fetch_sub(1, Ordering::Relaxed);
        }
    }
    state.in_flight.fetch_add(1, Ordering::Relaxed);
    let _in_flight = InFlight(state.in_flight.clone());
    let limit = state.config.body_limit_bytes;
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u128>().ok());
    let encoding = req
        .headers()
        .get(header::CONTENT_ENCODING)
        .map(|v| v.to_str().unwrap_or("?").trim().to_ascii_lowercase())
        .filter(|e| !e.is_empty() && e != "identity");
    let resp = if declared.is_some_and(|n| n > limit as u128) {
        ApiError::too_large(limit).into_response()
    } else if let Some(enc) = encoding {
        ApiError::encoded_body(&enc).into_response()
    } else {
        let mut req = req;
        req.extensions_mut().insert(BodyLimit(limit));
        req.extensions_mut().insert(state.0.clone());
        next.run(req).await
    };
    state.metrics.observe(
        &route,
        method,
        resp.status().as_u16(),
        t0.elapsed().as_secs_f64(),
    );
    let mut resp = resp;
    // Every answer is what its content type says: no browser is to guess otherwise.
    resp.headers_mut().insert(
        header::X_CONTENT_TYPE_OPTIONS,
        axum::http::HeaderValue::from_static("nosniff"),
    );
    resp
}

/// Whether the request carries the server's API key (or the server has none).
pub fn has_key(config: &Config, h: &axum::http::HeaderMap) -> bool {
    let Some(key) = &config.api_key else {
        return true;
    };
    let given = h
        .get("x-api-key")
        .and_then(|v| v.to_str().ok())
        .or_else(|| {
            h.get(header::AUTHORIZATION)
                .and_then(|v| v.to_str().ok())
                .and_then(|s| s.strip_prefix("Bearer "))
        });
    given == Some(key.as_str())
}

/// The API key, checked before the body of a mutating request is read.
async fn require_key(
    state: axum::extract::State<Arc<AppState>>,
    req: Request,
    next: Next,
) -> Response {
    if (req.method() == Method::POST || req.method() == Method::DELETE)
        && !has_key(&state.config, req.headers())
    {
        return ApiError::unauthorized().into_response();
    }
    next.run(req).await
}

/// The API key for every request to the impact record (reading included: the record holds
/// the lab's traces and test ids).
async fn require_key_to_read(
    state: axum::extract::State<Arc<AppState>>,
    req: Request,
    next: Next,
) -> Response {
    if !has_key(&state.config, req.headers()) {
        return ApiError::unauthorized().into_response();
    }
    next.run(req).await
}

fn panic_response(err: Box<dyn std::any::Any + Send + 'static>) -> Response {
    let what = err
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| err.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "unknown".into());
    tracing::error!(panic = %what, "handler panicked");
    ApiError::internal("the server hit a bug; it has been logged").into_response()
}

/// The router with every route and layer.
pub fn app(state: Arc<AppState>) -> Router {
    let cfg = state.config.clone();
    let timeout_s = cfg.request_timeout.as_secs_f64() + 1.0;
    let shed = move |err: tower::BoxError| async move {
        if err.is::<tower::load_shed::error::Overloaded>() {
            ApiError::overloaded("the server has as many requests in flight as it accepts")
                .into_response()
        } else if err.is::<tower::timeout::error::Elapsed>() {
            ApiError::timeout(timeout_s).into_response()
        } else {
            ApiError::internal(err.to_string()).into_response()
        }
    };
    let api = Router::new()
        .route("/v1/identify", post(handlers::identify))
        .route("/v1/read", post(handlers::read_trace))
        .route("/v1/simulate", post(handlers::simulate))
        .route("/v1/strategy", post(handlers::strategy))
        .route("/v1/stream", get(stream::stream))
        .route(
            "/v1/maps",
            get(handlers::list_maps)
                .post(handlers::post_map)
                .route_layer(middleware::from_fn_with_state(state.clone(), require_key)),
        )
        .route(
            "/v1/maps/{id}",
            get(handlers::get_map)
                .delete(handlers::delete_map)
                .route_layer(middleware::from_fn_with_state(state.clone(), require_key)),
        )
        .route("/v1/maps/{id}/file", get(handlers::get_map_file))
        .route(
            "/v1/calibrations",
            post(handlers::post_calibration)
                .route_layer(middleware::from_fn_with_state(state.clone(), require_key)),
        )
        .route(
            "/v1/impacts",
            get(impacts::list).route_layer(middleware::from_fn_with_state(
                state.clone(),
                require_key_to_read,
            )),
        )
        .route(
            "/v1/impacts/reidentify",
            post(impacts::reidentify_batch).route_layer(middleware::from_fn_with_state(
                state.clone(),
                require_key_to_read,
            )),
        )
        .route(
            "/v1/impacts/{id}",
            get(impacts::get_one)
                .delete(impacts::delete_one)
                .route_layer(middleware::from_fn_with_state(
                    state.clone(),
                    require_key_to_read,
                )),
        )
        .route(
            "/v1/impacts/{id}/report",
            get(impacts::report).route_layer(middleware::from_fn_with_state(
                state.clone(),
                require_key_to_read,
            )),
        )
        .route(
            "/v1/impacts/{id}/reidentify",
            post(impacts::reidentify_one).route_layer(middleware::from_fn_with_state(
                state.clone(),
                require_key_to_read,
            )),
        )
        .route("/v1/rig", get(handlers::get_rig))
        .route("/openapi.json", get(handlers::openapi_json))
        .route("/asyncapi.json", get(handlers::asyncapi_json))
        .route("/", get(web::index))
        .route("/api", get(web::api_reference))
        .route("/assets/{*path}", get(web::asset))
        .route("/examples/{name}", get(web::example))
        .fallback(handlers::not_found)
        .method_not_allowed_fallback(handlers::method_not_allowed);
    // The probes and metrics are never shed nor queued behind the API's in-flight limit: an
    // overloaded replica must not be restarted by its liveness probe.
    let ops = Router::new()
        .route("/healthz", get(handlers::healthz))
        .route("/readyz", get(handlers::readyz))
        .route("/metrics", get(handlers::metrics))
        .layer(middleware::from_fn_with_state(state.clone(), observe))
        .layer(
            ServiceBuilder::new()
                .layer(SetRequestIdLayer::x_request_id(CounterId::default()))
                .layer(PropagateRequestIdLayer::x_request_id())
                .layer(tower_http::catch_panic::CatchPanicLayer::custom(
                    panic_response,
                )),
        );
    api.layer(middleware::from_fn_with_state(state.clone(), observe))
        .layer(
            ServiceBuilder::new()
                .layer(SetRequestIdLayer::x_request_id(CounterId::default()))
                .layer(PropagateRequestIdLayer::x_request_id())
                .layer(tower_http::trace::TraceLayer::new_for_http())
                .layer(tower_http::catch_panic::CatchPanicLayer::custom(
                    panic_response,
                ))
                .layer(axum::error_handling::HandleErrorLayer::new(shed))
                .load_shed()
                .concurrency_limit(cfg.max_in_flight.max(1))
                .timeout(cfg.request_timeout + Duration::from_secs(1))
                .layer(tower_http::compression::CompressionLayer::new())
                .layer(axum::extract::DefaultBodyLimit::max(cfg.body_limit_bytes)),
        )
        .merge(ops)
        .with_state(state)
}

/// The OpenAPI document as pretty JSON (what `impactometer openapi` writes).
///
/// A property whose type is another schema (a `$ref`) carries no `default` here: the
/// referenced schema documents its own fields' defaults, and client generators (for example
/// openapi-python-client) cannot represent an object-valued default.
pub fn openapi_json() -> String {
    let mut v = match serde_json::to_value(handlers::openapi()) {
        Ok(v) => v,
        Err(e) => {
            return format!(
                "{{\"error\": \"the OpenAPI document could not be serialised: {e}\"}}\n"
            )
        }
    };
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(o) => {
                let is_ref = o.contains_key("$ref")
                    || ["oneOf", "allOf", "anyOf"].iter().any(|k| {
                        o.get(*k)
                            .and_then(|x| x.as_array())
                            .is_some_and(|a| a.iter().any(|s| s.get("$ref").is_some()))
                    });
                if is_ref && o.get("default").is_some_and(|d| d.is_object()) {
                    o.remove("default");
                }
                for x in o.values_mut() {
                    strip(x);
                }
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    strip(&mut v);
    let mut s = serde_json::to_string_pretty(&v).unwrap_or_else(|e| {
        format!("{{\"error\": \"the OpenAPI document could not be serialised: {e}\"}}")
    });
    s.push('\n');
    s
}

/// Status of a readiness probe.
pub fn ready(state: &AppState) -> StatusCode {
    if state.service.map_count() == 0 {
        StatusCode::SERVICE_UNAVAILABLE
    } else {
        StatusCode::OK
    }
}
