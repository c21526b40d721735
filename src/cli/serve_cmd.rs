//! The service and its clients: `serve`, `healthcheck`, `replay`, `openapi`, `asyncapi`.

use super::*;

#[cfg(feature = "server")]
#[derive(Clone, Copy, ValueEnum)]
pub enum LogFormat {
    Human,
    Json,
}

/// The stream's start message for `input` (its channels, rate and pressure), asking for
/// `estimator` when given.
#[cfg(feature = "server")]
fn start_message(input: &TraceInput, estimator: Option<&str>) -> serde_json::Value {
    let mut channels = vec!["contact_force_n"];
    if input.piston_acceleration_m_s2.is_some() {
        channels.push("piston_acceleration_m_s2");
    }
    let mut start = serde_json::json!({"sample_rate_hz": input.sample_rate_hz, "channels": channels, "initial_gauge_pressure_pa": input.initial_gauge_pressure_pa});
    if let Some(e) = estimator {
        start["estimator"] = e.into();
    }
    start
}

/// Streams a trace as a DAQ would; its blocks go out without Nagle's delay (a small block
/// must not wait for the last one's delayed ACK).
#[cfg(feature = "server")]
pub async fn replay(
    input: TraceInput,
    url: String,
    block: usize,
    realtime: bool,
    binary: bool,
    estimator: Option<&str>,
) -> Result<(), String> {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let (ws, _) = tokio_tungstenite::connect_async_with_config(url.as_str(), None, true)
        .await
        .map_err(|e| format!("{url}: {e}"))?;
    let (mut tx, mut rx) = ws.split();
    let fs = input.sample_rate_hz;
    let accel = input.piston_acceleration_m_s2.clone();
    let start = start_message(&input, estimator);
    tx.send(Message::Text(start.to_string().into()))
        .await
        .map_err(|e| e.to_string())?;
    match rx.next().await {
        Some(Ok(Message::Text(t))) => println!("{t}"),
        other => return Err(format!("no ready message: {other:?}")),
    }
    let t0 = std::time::Instant::now();
    let reader = tokio::spawn(async move {
        let mut n = 0usize;
        let mut lags = Vec::new();
        let mut closed = None;
        while let Some(Ok(m)) = rx.next().await {
            match m {
                Message::Text(t) => {
                    let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap_or_default();
                    let at = t0.elapsed().as_secs_f64();
                    // From the due time of the message's triggering sample (paced replays).
                    let lag = v["sample_index"]
                        .as_f64()
                        .map(|i| at - (i + 1.0) / fs)
                        .filter(|_| realtime);
                    lags.extend(lag);
                    println!(
                        "{:9.3} ms  {}{}",
                        at * 1e3,
                        t,
                        lag.map(|l| format!("  (+{:.3} ms after its sample)", l * 1e3))
                            .unwrap_or_default()
                    );
                    n += 1;
                }
                Message::Close(c) => {
                    closed = Some(match c {
                        Some(f) => format!("{} {}", u16::from(f.code), f.reason),
                        None => "without a code".into(),
                    });
                    break;
                }
                _ => {}
            }
        }
        (n, lags, closed)
    });
    let n = input.force_n.len();
    let mut k = 0usize;
    while k < n {
        let end = (k + block).min(n);
        if realtime {
            let due = std::time::Duration::from_secs_f64(end as f64 / fs);
            if let Some(wait) = due.checked_sub(t0.elapsed()) {
                tokio::time::sleep(wait).await;
            }
        }
        let msg = if binary {
            let mut b = Vec::with_capacity((end - k) * 8);
            for i in k..end {
                b.extend_from_slice(&(input.force_n[i] as f32).to_le_bytes());
                if let Some(a) = &accel {
                    b.extend_from_slice(&(a[i] as f32).to_le_bytes());
                }
            }
            Message::Binary(b.into())
        } else {
            let mut v = Vec::with_capacity((end - k) * 2);
            for i in k..end {
                v.push(input.force_n[i]);
                if let Some(a) = &accel {
                    v.push(a[i]);
                }
            }
            Message::Text(serde_json::to_string(&v).map_err(|e| e.to_string())?.into())
        };
        tx.send(msg).await.map_err(|e| e.to_string())?;
        k = end;
    }
    let sent_ms = t0.elapsed().as_secs_f64() * 1e3;
    // The answers to the last blocks, then a normal close; the server's close ends the reader.
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    let _ = tx
        .send(Message::Close(Some(
            tokio_tungstenite::tungstenite::protocol::CloseFrame {
                code: tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode::Normal,
                reason: "end of trace".into(),
            },
        )))
        .await;
    let (got, mut lags, closed) =
        match tokio::time::timeout(std::time::Duration::from_secs(2), reader).await {
            Ok(r) => r.map_err(|e| e.to_string())?,
            Err(_) => return Err("the server did not close the stream within 2 s".into()),
        };
    eprintln!(
        "sent {n} samples in {sent_ms:.1} ms ({:.1} ms of trace), received {got} messages; closed by the server: {}",
        n as f64 / fs * 1e3,
        closed.as_deref().unwrap_or("no close frame")
    );
    print_latencies(&mut lags, block as f64 / fs);
    Ok(())
}

#[cfg(feature = "server")]
/// Opens the maps folder (every *.json map, validated), or, when there is no folder, serves
/// the embedded reference map alone. The reference map is always served: from the folder when
/// it holds one, else embedded (a lab map added to the folder does not hide it).
pub fn open_maps(
    dir: &std::path::Path,
    lenient: bool,
    max_file_bytes: u64,
) -> Result<(Vec<MapFile>, Option<impactometer::api::maps_dir::MapsDir>), String> {
    let embedded = || MapFile::from_bytes(EMBEDDED_MAP, "embedded").map_err(|e| e.to_string());
    if !dir.is_dir() {
        tracing::warn!(folder = %dir.display(), "maps folder absent: serving the embedded reference map");
        return Ok((vec![embedded()?], None));
    }
    let (store, mut maps) =
        impactometer::api::maps_dir::MapsDir::open(dir.to_path_buf(), lenient, max_file_bytes)?;
    if !maps.iter().any(|m| m.id == "reference") {
        tracing::info!(folder = %dir.display(), "no reference map in the folder: serving the embedded one beside the folder's");
        maps.push(embedded()?);
    }
    Ok((maps, Some(store)))
}

#[cfg(feature = "server")]
/// Run the HTTP service on the maps folder (or the embedded map).
#[derive(Args)]
pub struct ServeArgs {
    /// Listen address.
    #[arg(long, env = "IMPACTOMETER_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: String,
    /// Folder of map files (*.json); when absent, the map embedded in the binary.
    #[arg(long, env = "IMPACTOMETER_MAPS", default_value = "maps")]
    pub maps: PathBuf,
    /// Look at the maps folder every this many seconds for maps added, changed or removed by
    /// other processes (0: only at startup).
    #[arg(long, env = "IMPACTOMETER_MAPS_WATCH_S", default_value_t = 2.0)]
    pub maps_watch_s: f64,
    /// At startup, skip map files that do not load (logged, reported in /readyz) instead of
    /// refusing to start: for replicas that share one maps volume.
    #[arg(long, env = "IMPACTOMETER_MAPS_LENIENT")]
    pub maps_lenient: bool,
    /// Map files larger than this are skipped and reported, before they are read (loading a
    /// map takes about ten times its size in memory).
    #[arg(long, env = "IMPACTOMETER_MAX_MAP_FILE_BYTES", default_value_t = impactometer::api::maps_dir::MAX_MAP_FILE_BYTES)]
    pub max_map_file_bytes: u64,
    /// Largest request body (bytes).
    #[arg(long, env = "IMPACTOMETER_BODY_LIMIT_BYTES", default_value_t = 32 * 1024 * 1024)]
    pub body_limit_bytes: usize,
    /// Time limit of one request (s).
    #[arg(long, env = "IMPACTOMETER_REQUEST_TIMEOUT_S", default_value_t = 30.0)]
    pub request_timeout_s: f64,
    /// Concurrent simulations, strategy optimisations and map builds (default: cores - 1,
    /// at least 1).
    #[arg(long, env = "IMPACTOMETER_COMPUTE_SLOTS")]
    pub compute_slots: Option<usize>,
    /// Concurrent identifications, a budget of their own (default: 2 per core).
    #[arg(long, env = "IMPACTOMETER_IDENTIFY_SLOTS")]
    pub identify_slots: Option<usize>,
    /// Open connections accepted at once.
    #[arg(long, env = "IMPACTOMETER_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,
    /// Time a connection has to send a request head (also the keep-alive idle time) (s).
    #[arg(long, env = "IMPACTOMETER_HEADER_TIMEOUT_S", default_value_t = 10.0)]
    pub header_timeout_s: f64,
    /// Concurrent WebSocket streams.
    #[arg(long, env = "IMPACTOMETER_MAX_STREAMS", default_value_t = 128)]
    pub max_streams: usize,
    /// Highest sampling rate of a stream (Hz).
    #[arg(
        long,
        env = "IMPACTOMETER_MAX_STREAM_RATE_HZ",
        default_value_t = 200_000.0
    )]
    pub max_stream_rate_hz: f64,
    /// On SIGTERM, computations in flight may finish within this time, then they are
    /// cancelled (s).
    #[arg(long, env = "IMPACTOMETER_SHUTDOWN_GRACE_S", default_value_t = 10.0)]
    pub shutdown_grace_s: f64,
    /// Request-body bytes held in memory at once, over all requests.
    #[arg(long, env = "IMPACTOMETER_BODY_BUDGET_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub body_budget_bytes: usize,
    /// Requests in flight before new ones are shed with 503.
    #[arg(long, env = "IMPACTOMETER_MAX_IN_FLIGHT", default_value_t = 1024)]
    pub max_in_flight: usize,
    /// API key (header X-Api-Key or Authorization: Bearer) required by the mutating routes
    /// (POST and DELETE on maps, calibrations and the record) and by every read of the impact
    /// record (GET /v1/impacts...). Unset: an open server. Empty: refused.
    #[arg(long, env = "IMPACTOMETER_API_KEY")]
    pub api_key: Option<String>,
    /// Log format.
    #[arg(long, env = "IMPACTOMETER_LOG_FORMAT", value_enum, default_value_t = LogFormat::Human)]
    pub log_format: LogFormat,
    /// The impact record.
    #[command(flatten)]
    pub record: super::impacts_cmd::RecordArgs,
    /// The inbox folder.
    #[command(flatten)]
    pub inbox: super::inbox_args::InboxArgs,
    /// The valve controller's webhook.
    #[command(flatten)]
    pub live: super::live_args::LiveArgs,
}

#[cfg(feature = "server")]
pub fn serve(args: ServeArgs) -> Result<(), String> {
    init_logging(args.log_format);
    check_serve_args(&args)?;
    let record_settings = args.record.settings()?;
    let record_at = args.record.location(Some(&args.maps));
    let (loaded, store) = open_maps(&args.maps, args.maps_lenient, args.max_map_file_bytes)?;
    let config = server_config(&args);
    let inbox = args.inbox.config()?;
    // The TLS clients (mqtts://, https:// webhook) use ring, named as the process's provider.
    impactometer::api::tls::install_provider();
    let webhook = args.live.webhook()?;
    let mqtt = args.live.mqtt()?;
    let strategies = load_strategy_maps(&args.maps)?;
    for m in &strategies {
        tracing::info!(id = %m.id, checksum = %m.checksum, "strategy map loaded");
    }
    let state = impactometer::api::AppState::with_store(loaded, strategies, config, store);
    if let Some(w) = webhook {
        tracing::info!(url = %w.url, "valve commands are POSTed to the controller");
        state.attach_valve_webhook(impactometer::api::valve_webhook::Webhook::new(w));
    }
    let asked = args.record.record.is_some();
    let records = open_record(record_at, record_settings, asked, &state)?;
    run_server(&args.addr, state, records, (inbox, mqtt))
}

/// Logs to stderr, human-readable or as JSON lines, filtered by `RUST_LOG` (default `info`).
#[cfg(feature = "server")]
fn init_logging(log_format: LogFormat) {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    match log_format {
        LogFormat::Human => tracing_subscriber::fmt().with_env_filter(filter).init(),
        LogFormat::Json => tracing_subscriber::fmt()
            .json()
            .with_env_filter(filter)
            .init(),
    }
}

/// Refuses limits outside their accepted ranges, naming the flag.
#[cfg(feature = "server")]
fn check_serve_args(a: &ServeArgs) -> Result<(), String> {
    if !(a.request_timeout_s.is_finite()
        && a.request_timeout_s > 0.0
        && a.request_timeout_s <= 3600.0)
    {
        return Err("--request-timeout-s: accepted (0, 3600]".into());
    }
    if a.body_limit_bytes < 1024 {
        return Err("--body-limit-bytes: accepted at least 1024".into());
    }
    if !(a.header_timeout_s.is_finite() && a.header_timeout_s > 0.0 && a.header_timeout_s <= 3600.0)
    {
        return Err("--header-timeout-s: accepted (0, 3600]".into());
    }
    let (lo, hi) = impactometer::identify::TRACE_RATE_RANGE_HZ;
    if !(a.max_stream_rate_hz.is_finite() && (lo..=hi).contains(&a.max_stream_rate_hz)) {
        return Err(format!("--max-stream-rate-hz: accepted [{lo}, {hi}]"));
    }
    if !(a.shutdown_grace_s.is_finite() && (0.0..=3600.0).contains(&a.shutdown_grace_s)) {
        return Err("--shutdown-grace-s: accepted [0, 3600]".into());
    }
    if a.api_key.as_deref().is_some_and(|k| k.trim().is_empty()) {
        return Err("--api-key (IMPACTOMETER_API_KEY): empty; give a key, or leave it unset for a server that asks none".into());
    }
    if a.body_budget_bytes < a.body_limit_bytes {
        return Err("--body-budget-bytes: accepted at least --body-limit-bytes".into());
    }
    if !(a.maps_watch_s.is_finite() && (0.0..=3600.0).contains(&a.maps_watch_s)) {
        return Err("--maps-watch-s: accepted [0, 3600]".into());
    }
    Ok(())
}

/// The server's configuration from the flags.
#[cfg(feature = "server")]
fn server_config(a: &ServeArgs) -> impactometer::api::Config {
    let mut config = impactometer::api::Config {
        body_limit_bytes: a.body_limit_bytes,
        body_budget_bytes: a.body_budget_bytes,
        request_timeout: std::time::Duration::from_secs_f64(a.request_timeout_s),
        header_read_timeout: std::time::Duration::from_secs_f64(a.header_timeout_s),
        shutdown_grace: std::time::Duration::from_secs_f64(a.shutdown_grace_s),
        max_in_flight: a.max_in_flight,
        max_connections: a.max_connections.max(1),
        max_streams: a.max_streams.max(1),
        api_key: a.api_key.clone(),
        maps_watch: (a.maps_watch_s > 0.0)
            .then(|| std::time::Duration::from_secs_f64(a.maps_watch_s)),
        ..Default::default()
    };
    config.limits.max_stream_sample_rate_hz = a.max_stream_rate_hz;
    if let Some(n) = a.compute_slots {
        config.compute_slots = n.max(1);
        config.limits.build_threads = n.max(1);
    }
    if let Some(n) = a.identify_slots {
        config.identify_slots = n.max(1);
    }
    config
}

/// Opens the impact record at `record_at`. Asked for (`asked`: --record), a record that does not open
/// stops startup; the default one beside the maps is left out with an error in the log.
#[cfg(feature = "server")]
fn open_record(
    record_at: Option<impactometer::record::writer::Location>,
    record_settings: impactometer::record::Settings,
    asked: bool,
    state: &impactometer::api::AppState,
) -> Result<Option<std::sync::Arc<impactometer::record::writer::Records>>, String> {
    // Asked for (--record), a record that does not open stops startup; the default one
    // beside the maps (a read-only folder, say) is left out with an error in the log, so
    // that a server that answered before still answers.
    let opened = record_at.map(|at| {
        let described = at.describe();
        (
            described,
            impactometer::record::writer::Records::open(at, record_settings),
        )
    });
    let records = match opened {
        Some((_, Err(e))) if asked => return Err(format!("--record: {e}")),
        Some((at, Err(e))) => {
            tracing::error!(
                record = %at,
                error = %e,
                "the default impact record does not open: running WITHOUT a record; give --record PATH (or a postgres:// URL), or --record off"
            );
            None
        }
        Some((_, Ok(r))) => {
            let r = std::sync::Arc::new(r);
            tracing::info!(
                record = %r.describe(),
                schema_version = r.schema_version().unwrap_or(0),
                records = r.count().unwrap_or(0),
                queue = record_settings.queue,
                "impact record open"
            );
            state.attach_records(r.clone());
            Some(r)
        }
        None => {
            tracing::info!("impact record off: identifications are not kept");
            None
        }
    };
    Ok(records)
}

/// Listens on `addr` and serves until ctrl-c or SIGTERM, then closes the record.
#[cfg(feature = "server")]
fn run_server(
    addr: &str,
    state: std::sync::Arc<impactometer::api::AppState>,
    records: Option<std::sync::Arc<impactometer::record::writer::Records>>,
    (inbox, mqtt): (
        Option<impactometer::api::inbox::InboxConfig>,
        Option<impactometer::api::mqtt::MqttConfig>,
    ),
) -> Result<(), String> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|e| format!("--addr {addr}: {e}"))?;
        let local = listener.local_addr().map_err(|e| e.to_string())?;
        tracing::info!(addr = %local, maps = state.service.map_count(), "impactometer listening");
        state.set_fallback_maps(vec![
            MapFile::from_bytes(EMBEDDED_MAP, "embedded").map_err(|e| e.to_string())?
        ]);
        let config = state.config.clone();
        if let Some(every) = config.maps_watch.filter(|_| state.maps_dir.is_some()) {
            impactometer::api::maps_dir::spawn_watcher(state.clone(), every);
        }
        if let Some(inbox) = inbox {
            tracing::info!(inbox = %inbox.dir.display(), "watching the inbox");
            impactometer::api::inbox::spawn(state.clone(), inbox);
        }
        if let Some(mqtt) = mqtt {
            tracing::info!(host = %mqtt.host, port = mqtt.port, tls = mqtt.secure, prefix = %mqtt.prefix, "identifying streams over the MQTT broker");
            tokio::spawn(impactometer::api::mqtt::run(state.clone(), mqtt));
        }
        let app = impactometer::api::app(state.clone());
        let streams_of = state.clone();
        let shutdown = async move {
            impactometer::api::shutdown_signal().await;
            // Cancel computations in flight and close open streams with 1001.
            state.begin_shutdown();
        };
        impactometer::api::run_with(listener, app, shutdown, &config)
            .await
            .map_err(|e| e.to_string())?;
        // Upgraded connections are no longer the HTTP server's: wait for the streams' close
        // frames (1001) before the process ends.
        streams_of.streams_closed(config.shutdown_grace).await;
        if let Some(r) = &records {
            // Every record accepted is written before the process ends.
            let s = r.close();
            tracing::info!(
                accepted = s.accepted,
                written = s.written,
                dropped_queue_full = s.dropped_full,
                failed = s.failed,
                "impact record closed"
            );
        }
        tracing::info!("stopped");
        Ok::<(), String>(())
    })
}

/// Probe a running server's /healthz (exit 0 when healthy): the container's HEALTHCHECK.
#[derive(Args)]
pub struct HealthcheckArgs {
    /// The server's listen address; 0.0.0.0 is probed on 127.0.0.1.
    #[arg(long, env = "IMPACTOMETER_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: String,
}

pub fn healthcheck(args: HealthcheckArgs) -> Result<(), String> {
    let HealthcheckArgs { addr } = args;

    use std::io::{Read, Write};
    let addr = addr
        .replace("0.0.0.0", "127.0.0.1")
        .replace("[::]", "[::1]");
    let sock: std::net::SocketAddr = std::net::ToSocketAddrs::to_socket_addrs(&addr)
        .map_err(|e| format!("--addr {addr}: {e}"))?
        .next()
        .ok_or_else(|| format!("--addr {addr}: no address"))?;
    let timeout = std::time::Duration::from_secs(2);
    let mut s =
        std::net::TcpStream::connect_timeout(&sock, timeout).map_err(|e| format!("{sock}: {e}"))?;
    s.set_read_timeout(Some(timeout))
        .map_err(|e| e.to_string())?;
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
        .map_err(|e| e.to_string())?;
    let mut head = [0u8; 12];
    s.read_exact(&mut head).map_err(|e| e.to_string())?;
    if &head[9..12] == b"200" {
        Ok(())
    } else {
        Err(format!(
            "{sock}: /healthz answered {}",
            String::from_utf8_lossy(&head)
        ))
    }
}

/// The latencies' summary of a paced replay (ms): median, p99, largest.
#[cfg(feature = "server")]
fn print_latencies(lags: &mut [f64], block_s: f64) {
    if lags.is_empty() {
        return;
    }
    lags.sort_by(f64::total_cmp);
    let q = |p: f64| lags[((lags.len() - 1) as f64 * p).round() as usize] * 1e3;
    eprintln!(
        "latency from the triggering sample's due time ({} messages, blocks of {:.2} ms): median {:.3} ms, p99 {:.3} ms, max {:.3} ms",
        lags.len(),
        block_s * 1e3,
        q(0.5),
        q(0.99),
        q(1.0)
    );
}

#[cfg(feature = "server")]
/// Stream a recorded trace to a server's /v1/stream as a DAQ would (JSON, CSV or UFF file),
/// and print what came back and when.
#[derive(Args)]
pub struct ReplayArgs {
    /// The trace file.
    pub trace: PathBuf,
    /// The stream endpoint.
    #[arg(long, default_value = "ws://127.0.0.1:8080/v1/stream")]
    pub url: String,
    /// Samples per block.
    #[arg(long, default_value_t = 250)]
    pub block_samples: usize,
    /// Send at the trace's real sampling rate (default: as fast as possible).
    #[arg(long)]
    pub realtime: bool,
    /// Send binary frames of little-endian f32 (default: JSON arrays).
    #[arg(long)]
    pub binary: bool,
    /// Initial gauge pressure (Pa); overrides the file's.
    #[arg(long)]
    pub pressure_pa: Option<f64>,
    /// Sampling rate (Hz), for a CSV without a time_s column.
    #[arg(long)]
    pub sample_rate_hz: Option<f64>,
    /// The anytime estimator the stream's start asks for (the server's default when absent).
    #[arg(long, value_enum)]
    pub estimator: Option<super::identify_cmd::EstimatorArg>,
}

#[cfg(feature = "server")]
pub fn replay_command(args: ReplayArgs) -> Result<(), String> {
    let ReplayArgs {
        trace,
        url,
        block_samples,
        realtime,
        binary,
        pressure_pa,
        sample_rate_hz,
        estimator,
    } = args;
    let estimator = estimator.map(|e| match e {
        super::identify_cmd::EstimatorArg::Bins => "bins",
        super::identify_cmd::EstimatorArg::Waveform => "waveform",
    });

    let input = read_trace_file(&trace, sample_rate_hz, pressure_pa)?;
    if block_samples == 0 {
        return Err("--block-samples: at least 1".into());
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    rt.block_on(replay(
        input,
        url,
        block_samples,
        realtime,
        binary,
        estimator,
    ))
}

#[cfg(feature = "server")]
/// Write the OpenAPI document (what openapi/openapi.json holds).
#[derive(Args)]
pub struct OpenapiArgs {
    /// Write here instead of standard output.
    #[arg(long, short)]
    pub output: Option<PathBuf>,
}

/// Write the AsyncAPI 3.0 document of the stream (WebSocket and MQTT).
#[cfg(feature = "server")]
#[derive(Args)]
pub struct AsyncapiArgs {
    /// Write here instead of standard output (committed at asyncapi/asyncapi.json).
    #[arg(long, short)]
    pub output: Option<PathBuf>,
}

#[cfg(feature = "server")]
pub fn asyncapi(args: AsyncapiArgs) -> Result<(), String> {
    write_out(&args.output, &impactometer::api::asyncapi::asyncapi_json())
}

#[cfg(feature = "server")]
pub fn openapi(args: OpenapiArgs) -> Result<(), String> {
    let OpenapiArgs { output } = args;

    write_out(&output, &impactometer::api::openapi_json())
}
