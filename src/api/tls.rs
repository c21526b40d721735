//! The TLS client of the live entrances: the broker's `mqtts://` and the valve webhook's
//! `https://`. rustls with the `ring` provider only, given explicitly (no process-wide
//! default is needed; [`install_provider`] sets one for any library that asks). The server's
//! name is always verified against the URL's host (a DNS name or an IP address in the
//! certificate's subjectAltName); there is no switch to turn verification off.
//!
//! Everything here works on bytes: the CLI reads the PEM files and names the flag each came
//! from (`what`), so every error says which flag and what is wrong.

use std::sync::Arc;

use rustls::pki_types::pem::{self, PemObject};
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use rustls::{ClientConfig, RootCertStore};

/// The crypto provider of every TLS client here: ring's. rustls 0.23.48 deprecated it for
/// lacking post-quantum key exchange (X25519MLKEM768, aws-lc-rs only); aws-lc-rs needs cmake
/// and a long C build, and the peers here (a broker, a valve controller on the plant's network)
/// are reached with X25519 or P-256 ECDHE.
#[allow(deprecated)]
fn ring() -> rustls::crypto::CryptoProvider {
    rustls::crypto::ring::default_provider()
}

/// The crypto provider of every TLS client here.
pub fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(ring())
}

/// Installs the ring provider as the process's default (a second call is harmless).
pub fn install_provider() {
    let _ = ring().install_default();
}

/// The certificates of a PEM bundle; an error names `what` when it has none or one is
/// unreadable.
pub fn certificates(pem_bytes: &[u8], what: &str) -> Result<Vec<CertificateDer<'static>>, String> {
    let mut out = Vec::new();
    for c in CertificateDer::pem_slice_iter(pem_bytes) {
        match c {
            Ok(c) => out.push(c),
            Err(e) => return Err(format!("{what}: not a readable PEM certificate ({e})")),
        }
    }
    if out.is_empty() {
        return Err(format!(
            "{what}: no certificate in the PEM (expected -----BEGIN CERTIFICATE----- blocks)"
        ));
    }
    Ok(out)
}

/// The trusted roots of a PEM bundle (a private CA's certificate, or several).
pub fn roots(pem_bytes: &[u8], what: &str) -> Result<RootCertStore, String> {
    let mut store = RootCertStore::empty();
    for (i, c) in certificates(pem_bytes, what)?.into_iter().enumerate() {
        store.add(c).map_err(|e| {
            format!(
                "{what}: certificate {} is not a CA certificate rustls accepts ({e})",
                i + 1
            )
        })?;
    }
    Ok(store)
}

/// The trusted roots from certificates already decoded (the system's bundle); the ones that do
/// not parse are skipped, none at all is an error naming `what`.
pub fn roots_of(certs: Vec<CertificateDer<'static>>, what: &str) -> Result<RootCertStore, String> {
    let mut store = RootCertStore::empty();
    store.add_parsable_certificates(certs);
    if store.is_empty() {
        return Err(format!("{what}: no usable CA certificate"));
    }
    Ok(store)
}

/// The private key of a PEM file (PKCS#8, PKCS#1 or SEC1).
pub fn private_key(pem_bytes: &[u8], what: &str) -> Result<PrivateKeyDer<'static>, String> {
    PrivateKeyDer::from_pem_slice(pem_bytes).map_err(|e| match e {
        pem::Error::NoItemsFound => format!(
            "{what}: no private key in the PEM (expected -----BEGIN PRIVATE KEY-----, RSA or EC PRIVATE KEY)"
        ),
        e => format!("{what}: not a readable PEM private key ({e})"),
    })
}

/// A client certificate (chain) and its key, for servers that require one (mutual TLS).
pub struct Identity {
    /// The certificate first, then its intermediates.
    pub chain: Vec<CertificateDer<'static>>,
    /// Its private key.
    pub key: PrivateKeyDer<'static>,
    /// The flags they came from, for errors (`--mqtt-cert F / --mqtt-key G`).
    pub what: String,
}

/// The client configuration: `roots` trusted, the server's name verified, `identity` shown
/// when the server asks for one; `alpn` offered (empty: none).
pub fn client_config(
    roots: RootCertStore,
    identity: Option<Identity>,
    alpn: &[&[u8]],
) -> Result<Arc<ClientConfig>, String> {
    let builder = ClientConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| format!("TLS: {e}"))?
        .with_root_certificates(roots);
    let mut config = match identity {
        None => builder.with_no_client_auth(),
        Some(id) => builder
            .with_client_auth_cert(id.chain, id.key)
            .map_err(|e| match e {
                rustls::Error::InconsistentKeys(_) => {
                    format!("{}: the key is not the certificate's key", id.what)
                }
                e => format!("{}: {e}", id.what),
            })?,
    };
    config.alpn_protocols = alpn.iter().map(|p| p.to_vec()).collect();
    Ok(Arc::new(config))
}

/// Why a connection failed, when TLS is the cause: the rustls error inside an I/O error (an
/// unknown issuer, a name mismatch, the server's alert such as "certificate required").
pub fn cause(e: &std::io::Error) -> Option<&rustls::Error> {
    e.get_ref()?.downcast_ref::<rustls::Error>()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pem_without_certificates_or_keys_is_named() {
        let e = certificates(b"hello", "--mqtt-ca f.pem").unwrap_err();
        assert!(e.starts_with("--mqtt-ca f.pem: no certificate"), "{e}");
        let e = private_key(b"", "--mqtt-key k.pem").unwrap_err();
        assert!(e.starts_with("--mqtt-key k.pem: no private key"), "{e}");
        let broken = b"-----BEGIN CERTIFICATE-----\n!!!!\n-----END CERTIFICATE-----\n";
        let e = certificates(broken, "--mqtt-ca f.pem").unwrap_err();
        assert!(e.contains("not a readable PEM certificate"), "{e}");
        let e = roots_of(Vec::new(), "the system's CA bundle").unwrap_err();
        assert!(e.contains("no usable CA certificate"), "{e}");
        // A configuration without a client certificate builds from any roots.
        let mut store = RootCertStore::empty();
        store.add_parsable_certificates(Vec::new());
        assert!(client_config(store, None, &[b"http/1.1"]).is_ok());
    }
}
