//! The valve controller's webhook: every valve command a stream makes is POSTed, as JSON, to
//! the URL given at `serve --valve-webhook`, with a bounded time per attempt and a bounded
//! number of retries with exponential backoff. Delivery runs on its own tasks (at most
//! [`MAX_IN_FLIGHT`] at once; one more command is dropped and counted): it never holds up the
//! stream that made the command. Every attempt carries the same body and the command's id in
//! `Idempotency-Key`, so a controller that saw the first attempt can ignore the retries.
//!
//! `https://` URLs go over TLS (rustls, ring provider; the controller's certificate checked
//! against the CA the CLI read, `--valve-webhook-ca` or the system's bundle, and its name
//! against the URL's host). The handshake is part of the attempt: inside its time limit, and a
//! handshake that fails is a failed attempt, retried and counted like a refused connection.

use std::sync::Arc;
use std::time::Duration;

use axum::http::{header, Request, StatusCode, Uri};
use hyper_util::rt::TokioIo;
use tokio::sync::Semaphore;

use super::AppState;
use crate::service::valve::ValveCommand;

/// Deliveries in progress at once; one more command is dropped (and counted).
pub const MAX_IN_FLIGHT: usize = 64;

/// Where and how commands are POSTed.
#[derive(Debug, Clone)]
pub struct WebhookConfig {
    /// `http://host:port/path` or `https://...` (with [`Self::tls`]).
    pub url: Uri,
    /// The TLS client of an `https://` URL, built by the CLI from its files.
    pub tls: Option<Arc<rustls::ClientConfig>>,
    /// Time limit of one attempt (connect, send, status line).
    pub timeout: Duration,
    /// Attempts after the first when one fails (a timeout, no connection, a 5xx, 408 or 429).
    pub retries: u32,
    /// Wait before the first retry; doubled for each next one.
    pub backoff: Duration,
}

impl WebhookConfig {
    /// Checks the URL: `http://` or `https://` with a host. An `https://` URL needs
    /// [`Self::with_tls`] before it is used.
    pub fn new(
        url: &str,
        timeout: Duration,
        retries: u32,
        backoff: Duration,
    ) -> Result<Self, String> {
        let uri: Uri = url
            .parse()
            .map_err(|e| format!("--valve-webhook {url}: {e}"))?;
        if !matches!(uri.scheme_str(), Some("http" | "https")) || uri.host().is_none() {
            return Err(format!(
                "--valve-webhook {url}: accepted http://host[:port]/path or https://host[:port]/path"
            ));
        }
        Ok(WebhookConfig {
            url: uri,
            tls: None,
            timeout,
            retries,
            backoff,
        })
    }

    /// Whether the URL is `https://`.
    pub fn secure(&self) -> bool {
        self.url.scheme_str() == Some("https")
    }

    /// The TLS client of an `https://` URL.
    pub fn with_tls(mut self, tls: Arc<rustls::ClientConfig>) -> Self {
        self.tls = Some(tls);
        self
    }
}

/// The webhook of a server.
pub struct Webhook {
    config: WebhookConfig,
    slots: Arc<Semaphore>,
}

impl Webhook {
    /// A webhook posting to `config.url`.
    pub fn new(config: WebhookConfig) -> Self {
        Webhook {
            config,
            slots: Arc::new(Semaphore::new(MAX_IN_FLIGHT)),
        }
    }
}

/// Hands a command to the webhook, if the server has one; returns at once.
pub fn dispatch(state: &Arc<AppState>, command: &ValveCommand) {
    let Some(hook) = state.valve_webhook() else {
        return;
    };
    let Ok(permit) = hook.slots.clone().try_acquire_owned() else {
        state.metrics.valve_webhook("dropped");
        return;
    };
    let body = match serde_json::to_string(command) {
        Ok(b) => b,
        Err(_) => return,
    };
    let (st, id) = (state.clone(), command.command_id.clone());
    tokio::spawn(async move {
        let Some(hook) = st.valve_webhook() else {
            return;
        };
        let outcome = deliver(&hook.config, &id, &body, &st).await;
        st.metrics.valve_webhook(outcome);
        drop(permit);
    });
}

/// What one attempt came to.
enum Attempt {
    Delivered,
    /// Worth another try (timeout, connection, 5xx, 408, 429).
    Retry(String),
    /// Refused for good (another 4xx): no retry.
    Refused(String),
}

async fn deliver(c: &WebhookConfig, id: &str, body: &str, st: &AppState) -> &'static str {
    let mut wait = c.backoff;
    for attempt in 0..=c.retries {
        if attempt > 0 {
            st.metrics.valve_webhook("retried");
            tokio::time::sleep(wait).await;
            wait = wait.saturating_mul(2);
        }
        let r = match tokio::time::timeout(c.timeout, post(c, id, body)).await {
            Err(_) => Attempt::Retry(format!("no answer within {:?}", c.timeout)),
            Ok(r) => r,
        };
        match r {
            Attempt::Delivered => return "delivered",
            Attempt::Refused(why) => {
                tracing::warn!(command_id = id, url = %c.url, %why, "valve webhook refused the command");
                return "failed";
            }
            Attempt::Retry(why) => {
                tracing::warn!(command_id = id, url = %c.url, attempt, %why, "valve webhook attempt failed");
            }
        }
    }
    "failed"
}

/// One attempt: connect (and the TLS handshake of an `https://` URL), POST, the status line.
async fn post(c: &WebhookConfig, id: &str, body: &str) -> Attempt {
    let url = &c.url;
    let host = url.host().unwrap_or("localhost");
    let port = url.port_u16().unwrap_or(if c.secure() { 443 } else { 80 });
    let tcp = match tokio::net::TcpStream::connect((host, port)).await {
        Ok(s) => s,
        Err(e) => return Attempt::Retry(format!("connect {host}:{port}: {e}")),
    };
    let _ = tcp.set_nodelay(true);
    if !c.secure() {
        return exchange(TokioIo::new(tcp), url, id, body).await;
    }
    let Some(tls) = &c.tls else {
        return Attempt::Refused("https:// without a TLS configuration".into());
    };
    // An IPv6 literal comes bracketed in the URI; the certificate names it bare.
    let name = host.trim_matches(['[', ']']).to_string();
    let Ok(name) = rustls::pki_types::ServerName::try_from(name) else {
        return Attempt::Refused(format!("{host} is not a name TLS can verify"));
    };
    let connector = tokio_rustls::TlsConnector::from(tls.clone());
    match connector.connect(name, tcp).await {
        Ok(s) => exchange(TokioIo::new(s), url, id, body).await,
        Err(e) => Attempt::Retry(match super::tls::cause(&e) {
            Some(t) => format!("TLS handshake with {host}:{port}: {t}"),
            None => format!("TLS handshake with {host}:{port}: {e}"),
        }),
    }
}

/// The HTTP/1.1 exchange of one attempt over a connected stream.
async fn exchange<T>(io: TokioIo<T>, url: &Uri, id: &str, body: &str) -> Attempt
where
    T: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    let host = url.host().unwrap_or("localhost");
    let (mut sender, conn) = match hyper::client::conn::http1::handshake(io).await {
        Ok(x) => x,
        Err(e) => return Attempt::Retry(format!("handshake: {e}")),
    };
    let conn = tokio::spawn(conn);
    let path = url.path_and_query().map(|p| p.as_str()).unwrap_or("/");
    let authority = url.authority().map(|a| a.as_str()).unwrap_or(host);
    let req = Request::post(path)
        .header(header::HOST, authority)
        .header(header::CONTENT_TYPE, "application/json")
        .header("idempotency-key", id)
        .body(axum::body::Body::from(body.to_string()));
    let req = match req {
        Ok(r) => r,
        Err(e) => return Attempt::Refused(format!("request: {e}")),
    };
    let r = match sender.send_request(req).await {
        Ok(resp) => {
            let s = resp.status();
            if s.is_success() {
                Attempt::Delivered
            } else if s.is_server_error()
                || s == StatusCode::REQUEST_TIMEOUT
                || s == StatusCode::TOO_MANY_REQUESTS
            {
                Attempt::Retry(format!("status {s}"))
            } else {
                Attempt::Refused(format!("status {s}"))
            }
        }
        Err(e) => Attempt::Retry(format!("send: {e}")),
    };
    conn.abort();
    r
}
