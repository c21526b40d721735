//! The HTTP service: an axum router over the library, thin by design. Handlers validate,
//! hand the numerics to the blocking pool behind a semaphore, and turn every error into RFC
//! 9457 problem+json.
//!
//! - [`app`] builds the router (tests call it directly or serve it on `127.0.0.1:0`);
//! - [`run`] serves it on a listener until the shutdown future resolves, finishing in-flight
//!   requests (graceful shutdown);
//! - [`openapi`] is the OpenAPI 3.1 document (committed at `openapi/openapi.json`).

pub mod error;
pub mod handlers;
pub mod metrics;
pub mod stream;

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, RwLock};
use std::time::Duration;

use axum::extract::{MatchedPath, Request};
use axum::http::{HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use tokio::sync::Semaphore;
use tower::ServiceBuilder;
use tower_http::request_id::{
    MakeRequestId, PropagateRequestIdLayer, RequestId, SetRequestIdLayer,
};

use crate::maps::MapFile;
use error::{ApiError, BodyLimit};
use metrics::Metrics;

/// Limits and settings of the service.
#[derive(Debug, Clone)]
pub struct Config {
    /// Largest request body (bytes).
    pub body_limit_bytes: usize,
    /// Time limit of one request, compute included.
    pub request_timeout: Duration,
    /// Concurrent computations (identifications, simulations, map builds).
    pub compute_slots: usize,
    /// How long a request may wait for a compute slot before it is shed with 503.
    pub queue_timeout: Duration,
    /// Requests in flight before new ones are shed with 503.
    pub max_in_flight: usize,
    /// API key for the mutating endpoints (`POST /v1/maps`); none = open.
    pub api_key: Option<String>,
    /// Most samples per channel a simulation may return.
    pub max_simulation_samples: usize,
    /// Longest simulation (s).
    pub max_simulation_duration_s: f64,
    /// Most scenarios of a map built over HTTP.
    pub max_map_scenarios: usize,
    /// Most maps held (built ones included).
    pub max_maps: usize,
}

impl Default for Config {
    fn default() -> Self {
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(2);
        Config {
            body_limit_bytes: 32 * 1024 * 1024,
            request_timeout: Duration::from_secs(30),
            compute_slots: 2 * cores,
            queue_timeout: Duration::from_secs(2),
            max_in_flight: 1024,
            api_key: None,
            max_simulation_samples: 100_000,
            max_simulation_duration_s: 2.0,
            max_map_scenarios: 20_000,
            max_maps: 32,
        }
    }
}

/// Shared state of the service.
pub struct AppState {
    /// Loaded maps by id.
    pub maps: RwLock<BTreeMap<String, Arc<MapFile>>>,
    /// The map used when a request names none.
    pub default_map: String,
    /// Limits.
    pub config: Config,
    /// Compute slots.
    pub compute: Arc<Semaphore>,
    /// Metrics registry.
    pub metrics: Metrics,
    /// The strategy map behind the valve recommendations, when one is loaded.
    pub strategy: Option<Arc<crate::strategy::map::StrategyMap>>,
}

impl AppState {
    /// State over the given maps; the first is the default unless one is named `reference`.
    pub fn new(maps: Vec<MapFile>, config: Config) -> Arc<AppState> {
        Self::with_strategy(maps, None, config)
    }

    /// State over the given maps and strategy map.
    pub fn with_strategy(
        maps: Vec<MapFile>,
        strategy: Option<crate::strategy::map::StrategyMap>,
        config: Config,
    ) -> Arc<AppState> {
        let default_map = maps
            .iter()
            .find(|m| m.id == "reference")
            .or(maps.first())
            .map(|m| m.id.clone())
            .unwrap_or_default();
        let metrics = Metrics::default();
        metrics.set_maps_loaded(maps.len());
        Arc::new(AppState {
            maps: RwLock::new(
                maps.into_iter()
                    .map(|m| (m.id.clone(), Arc::new(m)))
                    .collect(),
            ),
            default_map,
            compute: Arc::new(Semaphore::new(config.compute_slots.max(1))),
            config,
            metrics,
            strategy: strategy.map(Arc::new),
        })
    }

    /// The map `id`, or the default one.
    pub fn map(&self, id: Option<&str>) -> Result<Arc<MapFile>, ApiError> {
        let maps = self.maps.read().unwrap_or_else(|p| p.into_inner());
        let id = id.unwrap_or(&self.default_map);
        maps.get(id)
            .cloned()
            .ok_or_else(|| ApiError::unknown_map(id, &maps.keys().cloned().collect::<Vec<_>>()))
    }

    /// Runs `f` on the blocking pool once a compute slot is free (shedding with 503 after the
    /// queue timeout), within the request timeout.
    pub async fn compute<T, F>(&self, f: F) -> Result<T, ApiError>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        let permit = tokio::time::timeout(
            self.config.queue_timeout,
            self.compute.clone().acquire_owned(),
        )
        .await
        .map_err(|_| ApiError::overloaded())?
        .map_err(|_| ApiError::internal("compute pool closed"))?;
        let task = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            f()
        });
        match tokio::time::timeout(self.config.request_timeout, task).await {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(e)) => Err(ApiError::internal(format!("computation failed: {e}"))),
            Err(_) => Err(ApiError::timeout(self.config.request_timeout.as_secs_f64())),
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

async fn observe(state: axum::extract::State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let method = req.method().to_string();
    let t0 = std::time::Instant::now();
    let mut req = req;
    req.extensions_mut()
        .insert(BodyLimit(state.config.body_limit_bytes));
    let resp = next.run(req).await;
    state.metrics.observe(
        &route,
        &method,
        resp.status().as_u16(),
        t0.elapsed().as_secs_f64(),
    );
    resp
}

async fn shed(err: tower::BoxError) -> Response {
    if err.is::<tower::load_shed::error::Overloaded>() {
        ApiError::overloaded().into_response()
    } else if err.is::<tower::timeout::error::Elapsed>() {
        ApiError::timeout(0.0).into_response()
    } else {
        ApiError::internal(err.to_string()).into_response()
    }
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
    let api = Router::new()
        .route("/v1/identify", post(handlers::identify))
        .route("/v1/simulate", post(handlers::simulate))
        .route("/v1/strategy", post(handlers::strategy))
        .route("/v1/stream", get(stream::stream))
        .route(
            "/v1/maps",
            get(handlers::list_maps).post(handlers::post_map),
        )
        .route("/v1/maps/{id}", get(handlers::get_map))
        .route("/v1/rig", get(handlers::get_rig))
        .route("/healthz", get(handlers::healthz))
        .route("/readyz", get(handlers::readyz))
        .route("/metrics", get(handlers::metrics))
        .route("/openapi.json", get(handlers::openapi_json))
        .fallback(handlers::not_found)
        .method_not_allowed_fallback(handlers::method_not_allowed);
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
        .with_state(state)
}

/// Serves `app` on `listener` until `shutdown` resolves; in-flight requests are finished.
pub async fn run(
    listener: tokio::net::TcpListener,
    app: Router,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    axum::serve(listener, app)
        .with_graceful_shutdown(shutdown)
        .await
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
    tracing::info!("shutdown signal received: finishing in-flight requests");
}

/// The OpenAPI document as pretty JSON (what `impactometer openapi` writes).
///
/// A property whose type is another schema (a `$ref`) carries no `default` here: the
/// referenced schema documents its own fields' defaults, and client generators (for example
/// openapi-python-client) cannot represent an object-valued default.
pub fn openapi_json() -> String {
    let mut v = serde_json::to_value(handlers::openapi()).unwrap_or_default();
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
    let mut s = serde_json::to_string_pretty(&v).unwrap_or_default();
    s.push('\n');
    s
}

/// Status of a readiness probe.
pub fn ready(state: &AppState) -> StatusCode {
    if state.maps.read().map(|m| m.is_empty()).unwrap_or(true) {
        StatusCode::SERVICE_UNAVAILABLE
    } else {
        StatusCode::OK
    }
}
