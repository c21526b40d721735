//! `serve --mqtt URL`, `serve --valve-webhook URL`: the flags of the live entrances, their TLS
//! files read here (the library's `api::tls` builds the client from the bytes).

use std::path::{Path, PathBuf};

use clap::Args;
use impactometer::api::tls;

/// The broker entrance and where valve commands go besides the stream.
#[derive(Args, Clone, Default)]
pub struct LiveArgs {
    /// Identify streams over this MQTT broker: mqtt://[user[:password]@]host[:port], or
    /// mqtts://... over TLS (port 8883) (docs/stream.md#over-an-mqtt-broker).
    #[arg(long, env = "IMPACTOMETER_MQTT")]
    pub mqtt: Option<String>,
    /// mqtts: the CA certificate(s) the broker's certificate must chain to (PEM). Without it,
    /// the system's CA bundle (SSL_CERT_FILE, else /etc/ssl/certs); a broker with a private CA
    /// needs this.
    #[arg(long, env = "IMPACTOMETER_MQTT_CA", value_name = "FILE")]
    pub mqtt_ca: Option<PathBuf>,
    /// mqtts: the client certificate (PEM, with its intermediates) for a broker that requires
    /// one; with --mqtt-key.
    #[arg(long, env = "IMPACTOMETER_MQTT_CERT", value_name = "FILE")]
    pub mqtt_cert: Option<PathBuf>,
    /// mqtts: the client certificate's private key (PEM: PKCS#8, PKCS#1 or SEC1).
    #[arg(long, env = "IMPACTOMETER_MQTT_KEY", value_name = "FILE")]
    pub mqtt_key: Option<PathBuf>,
    /// The broker's user name (overrides the URL's).
    #[arg(long, env = "IMPACTOMETER_MQTT_USER")]
    pub mqtt_user: Option<String>,
    /// The broker's password (overrides the URL's; prefer the environment variable).
    #[arg(long, env = "IMPACTOMETER_MQTT_PASSWORD", hide_env_values = true)]
    pub mqtt_password: Option<String>,
    /// First topic level(s): streams in under PREFIX/in/ID/{start,json,f32}, answers out
    /// under PREFIX/out/ID/TYPE.
    #[arg(long, env = "IMPACTOMETER_MQTT_PREFIX", default_value = "impactometer")]
    pub mqtt_prefix: String,
    /// The service's MQTT client id (default impactometer-PID).
    #[arg(long, env = "IMPACTOMETER_MQTT_CLIENT_ID")]
    pub mqtt_client_id: Option<String>,
    /// POST every valve command (JSON) to this controller URL (http://host:port/path or
    /// https://...), with a bounded time per attempt and bounded retries; never holds up a
    /// stream.
    #[arg(long, env = "IMPACTOMETER_VALVE_WEBHOOK")]
    pub valve_webhook: Option<String>,
    /// https webhook: the CA certificate(s) the controller's certificate must chain to (PEM).
    /// Without it, the system's CA bundle.
    #[arg(long, env = "IMPACTOMETER_VALVE_WEBHOOK_CA", value_name = "FILE")]
    pub valve_webhook_ca: Option<PathBuf>,
    /// Time limit of one webhook attempt (ms).
    #[arg(
        long,
        env = "IMPACTOMETER_VALVE_WEBHOOK_TIMEOUT_MS",
        default_value_t = 200
    )]
    pub valve_webhook_timeout_ms: u64,
    /// Attempts after the first when one fails (timeout, no connection, 5xx, 408, 429).
    #[arg(long, env = "IMPACTOMETER_VALVE_WEBHOOK_RETRIES", default_value_t = 3)]
    pub valve_webhook_retries: u32,
    /// Wait before the first retry (ms), doubled for each next one.
    #[arg(
        long,
        env = "IMPACTOMETER_VALVE_WEBHOOK_BACKOFF_MS",
        default_value_t = 20
    )]
    pub valve_webhook_backoff_ms: u64,
}

impl LiveArgs {
    /// The broker entrance's configuration, none without --mqtt.
    pub fn mqtt(&self) -> Result<Option<impactometer::api::mqtt::MqttConfig>, String> {
        let Some(url) = &self.mqtt else {
            return Ok(None);
        };
        let mut c = impactometer::api::mqtt::MqttConfig::parse(url)?;
        if let Some(u) = &self.mqtt_user {
            c.user = Some(u.clone());
        }
        if let Some(p) = &self.mqtt_password {
            c.password = Some(p.clone());
        }
        let p = self.mqtt_prefix.trim_matches('/');
        if p.is_empty() || p.contains(['+', '#']) || p.len() > 200 {
            return Err("--mqtt-prefix: accepted 1 to 200 characters, no + or #".into());
        }
        c.prefix = p.to_string();
        if let Some(id) = &self.mqtt_client_id {
            if id.is_empty() || id.len() > 128 {
                return Err("--mqtt-client-id: accepted 1 to 128 characters".into());
            }
            c.client_id = id.clone();
        }
        let files = [
            ("--mqtt-ca", &self.mqtt_ca),
            ("--mqtt-cert", &self.mqtt_cert),
            ("--mqtt-key", &self.mqtt_key),
        ];
        if !c.secure {
            if let Some((flag, _)) = files.iter().find(|(_, f)| f.is_some()) {
                return Err(format!(
                    "{flag}: given with a plain mqtt:// URL; TLS is mqtts://host[:port]"
                ));
            }
            return Ok(Some(c));
        }
        let identity = match (&self.mqtt_cert, &self.mqtt_key) {
            (None, None) => None,
            (Some(cert), Some(key)) => Some(identity(cert, key, "--mqtt-cert", "--mqtt-key")?),
            (Some(_), None) => return Err("--mqtt-cert: given without --mqtt-key".into()),
            (None, Some(_)) => return Err("--mqtt-key: given without --mqtt-cert".into()),
        };
        let roots = trusted(self.mqtt_ca.as_deref(), "--mqtt-ca")?;
        c.tls = Some(tls::client_config(roots, identity, &[])?);
        Ok(Some(c))
    }

    /// The webhook's configuration, none without --valve-webhook.
    pub fn webhook(
        &self,
    ) -> Result<Option<impactometer::api::valve_webhook::WebhookConfig>, String> {
        let Some(url) = &self.valve_webhook else {
            return Ok(None);
        };
        if !(1..=60_000).contains(&self.valve_webhook_timeout_ms) {
            return Err("--valve-webhook-timeout-ms: accepted [1, 60000]".into());
        }
        if self.valve_webhook_retries > 10 {
            return Err("--valve-webhook-retries: accepted [0, 10]".into());
        }
        if self.valve_webhook_backoff_ms > 10_000 {
            return Err("--valve-webhook-backoff-ms: accepted [0, 10000]".into());
        }
        let c = impactometer::api::valve_webhook::WebhookConfig::new(
            url,
            std::time::Duration::from_millis(self.valve_webhook_timeout_ms),
            self.valve_webhook_retries,
            std::time::Duration::from_millis(self.valve_webhook_backoff_ms),
        )?;
        if !c.secure() {
            if self.valve_webhook_ca.is_some() {
                return Err(
                    "--valve-webhook-ca: given with a plain http:// URL; TLS is https://".into(),
                );
            }
            return Ok(Some(c));
        }
        let roots = trusted(self.valve_webhook_ca.as_deref(), "--valve-webhook-ca")?;
        let config = tls::client_config(roots, None, &[b"http/1.1"])?;
        Ok(Some(c.with_tls(config)))
    }
}

/// The bytes of a file given at `flag`; the error names both.
fn read(path: &Path, flag: &str) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("{flag} {}: cannot read it ({e})", path.display()))
}

/// The roots a TLS client trusts: the PEM file given at `flag`, else the system's CA bundle.
fn trusted(ca: Option<&Path>, flag: &str) -> Result<rustls::RootCertStore, String> {
    if let Some(path) = ca {
        return tls::roots(&read(path, flag)?, &format!("{flag} {}", path.display()));
    }
    let system = rustls_native_certs::load_native_certs();
    if system.certs.is_empty() {
        let why = system
            .errors
            .first()
            .map(|e| format!(" ({e})"))
            .unwrap_or_default();
        return Err(format!(
            "{flag}: not given, and the system has no CA bundle{why}: give the server's CA certificate (PEM) with {flag} FILE"
        ));
    }
    tls::roots_of(
        system.certs,
        &format!("{flag}: not given, and the system's CA bundle"),
    )
}

/// A client certificate and its key from their PEM files.
fn identity(
    cert: &Path,
    key: &Path,
    cert_flag: &str,
    key_flag: &str,
) -> Result<tls::Identity, String> {
    let cert_what = format!("{cert_flag} {}", cert.display());
    let key_what = format!("{key_flag} {}", key.display());
    Ok(tls::Identity {
        chain: tls::certificates(&read(cert, cert_flag)?, &cert_what)?,
        key: tls::private_key(&read(key, key_flag)?, &key_what)?,
        what: format!("{cert_what} / {key_what}"),
    })
}
