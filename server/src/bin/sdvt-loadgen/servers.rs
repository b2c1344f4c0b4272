//! The servers under measurement: the untrained checkpoint sdvt-loadgen serves, an sdvt-server
//! process started on it (stopped when dropped), and gRPC connections in clear text or TLS.

use crate::{Client, ACTION_DIM, OBS_DIM};
use anyhow::Context;
use rustls::pki_types::ServerName;
use rustls::ClientConfig;
use sdvt_core::checkpoint::{self, BenchmarkRecord, CheckpointInfo};
use sdvt_core::{BenchmarkSpec, Config, Dims, SdvtModel};
use sdvt_server::proto::policy_service_client::PolicyServiceClient;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use tokio_rustls::TlsConnector;
use tonic::transport::Channel;

pub(crate) fn paper_checkpoint(dir: &Path) -> anyhow::Result<PathBuf> {
    let spec = BenchmarkSpec { name: "metaworld:ML10".into(), num_train_tasks: 10 };
    let (config, source) = Config::resolve("sdvt-lw", Some("paper"), &spec, &[])?;
    let model = SdvtModel::new(&config, Dims { obs_dim: OBS_DIM, action_dim: ACTION_DIM }, tch::Device::Cpu, 0);
    let info = CheckpointInfo {
        source,
        benchmark: BenchmarkRecord { name: spec.name, ..Default::default() },
        frames: 0,
        wall_time_s: 0.0,
        git_commit: None,
    };
    let path = dir.join("sdvt-lw-paper");
    checkpoint::save(&model, &info, &path)?;
    Ok(path)
}

pub(crate) struct Spawned {
    pub(crate) child: Child,
}

impl Drop for Spawned {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub(crate) fn start_server(checkpoint: &Path, extra: &[String]) -> anyhow::Result<(Spawned, String)> {
    let exe = std::env::current_exe()?;
    let bin = exe.with_file_name("sdvt-server");
    let mut child = Command::new(&bin)
        .args(["--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--log", "warn"])
        .arg("--model")
        .arg(format!("paper={}", checkpoint.display()))
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting {}", bin.display()))?;
    let stdout = child.stdout.take().context("stdout")?;
    let spawned = Spawned { child };
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line)?;
    let grpc = line
        .split_whitespace()
        .find_map(|p| p.strip_prefix("grpc="))
        .with_context(|| format!("unexpected first line {line:?}"))?
        .to_owned();
    Ok((spawned, grpc))
}

/// A connection to `target`, over TLS with `tls` (ALPN h2), else HTTP/2 in clear text.
pub(crate) async fn connect(target: &str, tls: Option<&TlsConnector>) -> anyhow::Result<Client> {
    let endpoint = Channel::from_shared(format!("http://{target}"))?.tcp_nodelay(true);
    let channel = match tls {
        None => endpoint.connect().await?,
        Some(connector) => {
            let (connector, addr) = (connector.clone(), target.to_owned());
            let dial = tower::service_fn(move |_: http::Uri| {
                let (connector, addr) = (connector.clone(), addr.clone());
                async move {
                    let tcp = tokio::net::TcpStream::connect(&addr).await?;
                    tcp.set_nodelay(true)?;
                    let host = addr.rsplit_once(':').map_or(addr.as_str(), |(host, _)| host).to_owned();
                    let name = ServerName::try_from(host).map_err(std::io::Error::other)?;
                    let stream = connector.connect(name, tcp).await?;
                    Ok::<_, std::io::Error>(hyper_util::rt::TokioIo::new(stream))
                }
            });
            endpoint.connect_with_connector(dial).await?
        }
    };
    Ok(PolicyServiceClient::new(channel))
}

/// A TLS client that trusts the CA in `ca` and offers HTTP/2, with the server's provider.
pub(crate) fn tls_connector(ca: &Path) -> anyhow::Result<TlsConnector> {
    let roots = sdvt_server::tls::read_roots(ca, "--tls-ca")?;
    let mut config = ClientConfig::builder_with_provider(sdvt_server::tls::provider())
        .with_safe_default_protocol_versions()?
        .with_root_certificates(roots)
        .with_no_client_auth();
    config.alpn_protocols = vec![b"h2".to_vec()];
    Ok(TlsConnector::from(Arc::new(config)))
}
