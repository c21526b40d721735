//! TLS fixtures: the test broker's TLS listeners (scripts/mosquitto_test_server.sh) and
//! certificates made fresh by `openssl` (scripts/test_certs.sh), read back through the
//! library's `api::tls` as the CLI reads its files.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use impactometer::api::tls;

/// The test broker's TLS listeners and the folder of their certificates.
pub struct TlsBroker {
    /// `mqtt://` on the same broker's plain listener.
    pub plain: String,
    /// `mqtts://` on the listener that checks only the server's certificate (127.0.0.1).
    pub url: String,
    /// `mqtts://` on the listener that requires a client certificate (localhost).
    pub mtls_url: String,
    /// `ca.pem`, `client.pem`, `client.key`, `other-ca.pem`, ... (scripts/test_certs.sh).
    pub certs: PathBuf,
}

/// The test broker's TLS side: the folder IMPACTOMETER_TEST_MQTT_DIR (`.ci/run` sets it),
/// else the broker scripts/mosquitto_test_server.sh starts (or finds running) when Debian's
/// `mosquitto` is installed. Without either, skipped with a message, except on CI.
pub fn mqtt_tls() -> Option<TlsBroker> {
    let dir = match std::env::var("IMPACTOMETER_TEST_MQTT_DIR") {
        Ok(d) if !d.is_empty() => PathBuf::from(d),
        _ => {
            if !super::mosquitto_installed() {
                assert!(
                    std::env::var("CI").is_err(),
                    "CI must run the MQTT TLS tests: install Debian's mosquitto (.ci/run does)"
                );
                eprintln!("mosquitto is not installed: the MQTT TLS tests are skipped");
                return None;
            }
            super::mosquitto(&[], &[]);
            PathBuf::from(
                std::env::var("MQTTTEST_DIR")
                    .unwrap_or_else(|_| "/tmp/impactometer-mqtttest".into()),
            )
        }
    };
    let read = |f: &str| {
        std::fs::read_to_string(dir.join(f))
            .unwrap_or_else(|e| {
                panic!(
                    "{}: {e} (scripts/mosquitto_test_server.sh writes it)",
                    dir.join(f).display()
                )
            })
            .trim()
            .to_string()
    };
    Some(TlsBroker {
        plain: read("mqtt_url"),
        url: read("mqtts_url"),
        mtls_url: read("mtls_url"),
        certs: dir.join("tls"),
    })
}

/// A folder of fresh certificates (scripts/test_certs.sh), one per `name` and test process.
pub fn certs(name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("impactometer-certs-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = std::process::Command::new("bash")
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/scripts/test_certs.sh"
        ))
        .arg(&dir)
        .output()
        .expect("bash runs");
    assert!(
        out.status.success(),
        "scripts/test_certs.sh: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir
}

/// The TLS client the CLI builds: trusting the PEM file `ca`, showing `identity` (certificate,
/// key) when given.
pub fn client(
    ca: &Path,
    identity: Option<(&Path, &Path)>,
    alpn: &[&[u8]],
) -> Arc<rustls::ClientConfig> {
    let roots = tls::roots(&std::fs::read(ca).unwrap(), "ca").unwrap();
    let identity = identity.map(|(c, k)| tls::Identity {
        chain: tls::certificates(&std::fs::read(c).unwrap(), "cert").unwrap(),
        key: tls::private_key(&std::fs::read(k).unwrap(), "key").unwrap(),
        what: "identity".into(),
    });
    tls::client_config(roots, identity, alpn).unwrap()
}

/// A TLS server configuration with `dir`'s server certificate (localhost, 127.0.0.1).
pub fn server(dir: &Path, alpn: &[&[u8]]) -> Arc<rustls::ServerConfig> {
    let chain =
        tls::certificates(&std::fs::read(dir.join("server.pem")).unwrap(), "server").unwrap();
    let key = tls::private_key(&std::fs::read(dir.join("server.key")).unwrap(), "key").unwrap();
    let mut c = rustls::ServerConfig::builder_with_provider(tls::provider())
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_no_client_auth()
        .with_single_cert(chain, key)
        .unwrap();
    c.alpn_protocols = alpn.iter().map(|p| p.to_vec()).collect();
    Arc::new(c)
}
