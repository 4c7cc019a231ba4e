//! TLS for the gRPC port (rustls): a server certificate, and optionally a CA that every client's
//! certificate must be signed by (mTLS). The metrics port stays plain HTTP: it is for the
//! scraper on the pod's network, and is off or on loopback unless told otherwise.

use std::path::{Path, PathBuf};
use std::time::Duration;
use tonic::transport::{Certificate, Identity, ServerTlsConfig};

/// How long a client has to finish the TLS handshake. Handshakes run beside each other, so a
/// slow one holds only its own connection; the timeout frees it.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// `skilldiffuser serve`'s TLS flags.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct TlsConfig {
    /// Server certificate chain (PEM). With --tls-key the gRPC port speaks TLS only.
    #[arg(long, env = "SKILLDIFFUSER_TLS_CERT", value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// The server certificate's private key (PEM).
    #[arg(long, env = "SKILLDIFFUSER_TLS_KEY", value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
    /// CA certificate(s) (PEM) that clients' certificates must be signed by: with it, a client
    /// without such a certificate cannot connect (mTLS).
    #[arg(long, env = "SKILLDIFFUSER_TLS_CLIENT_CA", value_name = "FILE")]
    pub tls_client_ca: Option<PathBuf>,
}

fn read(path: &Path, flag: &str) -> anyhow::Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| anyhow::anyhow!("reading {flag} {}: {e}", path.display()))
}

impl TlsConfig {
    /// The server's TLS settings, or `None` for plaintext. Fails on a missing half of the pair
    /// or an unreadable file (a malformed one fails when the server is built).
    pub fn server_config(&self) -> anyhow::Result<Option<ServerTlsConfig>> {
        let (cert, key) = match (&self.tls_cert, &self.tls_key) {
            (Some(c), Some(k)) => (c, k),
            (None, None) => {
                anyhow::ensure!(
                    self.tls_client_ca.is_none(),
                    "--tls-client-ca needs --tls-cert and --tls-key"
                );
                return Ok(None);
            }
            _ => anyhow::bail!("--tls-cert and --tls-key go together"),
        };
        let identity = Identity::from_pem(read(cert, "--tls-cert")?, read(key, "--tls-key")?);
        let mut tls = ServerTlsConfig::new()
            .identity(identity)
            .timeout(HANDSHAKE_TIMEOUT);
        if let Some(ca) = &self.tls_client_ca {
            tls = tls.client_ca_root(Certificate::from_pem(read(ca, "--tls-client-ca")?));
        }
        Ok(Some(tls))
    }
}
