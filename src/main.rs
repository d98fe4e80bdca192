use std::path::PathBuf;

use clap::{Parser, Subcommand};

use trestle::config::Config;
use trestle::{Role, Service};

#[derive(Parser)]
#[command(
    name = "trestle",
    version,
    about = "Bridge and structure inspection service"
)]
struct Cli {
    /// TOML config file (layered: defaults < file < TRESTLE_* env < flags).
    #[arg(long, global = true, env = "TRESTLE_CONFIG")]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

/// What `serve` and `worker` share.
#[derive(clap::Args)]
struct ProcessArgs {
    /// Where the database and files live (env TRESTLE_DATA_DIR).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Log as JSON lines.
    #[arg(long)]
    log_json: bool,
    /// Task workers in this process (env TRESTLE_QUEUE__WORKERS); `serve --workers 0`
    /// answers the API only, for `trestle worker` processes to run the tasks.
    #[arg(long)]
    workers: Option<usize>,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP service and its workers.
    Serve {
        /// Address to bind, e.g. 127.0.0.1:8080 (env TRESTLE_LISTEN).
        #[arg(long)]
        listen: Option<String>,
        #[command(flatten)]
        process: ProcessArgs,
    },
    /// Run tasks from the shared queue, and serve no API: only /healthz, /readyz and /metrics
    /// on an address of its own. Any number may run beside `trestle serve` processes.
    Worker {
        /// Address of its health and metrics endpoints.
        #[arg(long, default_value = "127.0.0.1:9091")]
        listen: String,
        #[command(flatten)]
        process: ProcessArgs,
    },
    /// Print the OpenAPI document.
    Openapi,
    /// Exit 0 if the service at the configured listen address answers `GET /healthz` with 200
    /// (a container's health check; no shell needed).
    Healthcheck {
        /// Address to ask, e.g. 127.0.0.1:8080; defaults to the configured `listen`.
        #[arg(long)]
        addr: Option<String>,
        /// Seconds to wait for the answer.
        #[arg(long, default_value_t = 5)]
        timeout: u64,
    },
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Openapi => {
            println!(
                "{}",
                serde_json::to_string_pretty(&trestle::api::openapi())?
            );
            Ok(())
        }
        Command::Healthcheck { addr, timeout } => {
            let listen = match addr {
                Some(a) => a,
                None => Config::load(cli.config.as_deref(), serde_json::json!({}))?.listen,
            };
            let target = trestle::healthcheck::target(&listen)?;
            trestle::healthcheck::check(target, std::time::Duration::from_secs(timeout))?;
            println!("healthy: {target}");
            Ok(())
        }
        Command::Serve { listen, process } => {
            run(cli.config.as_deref(), listen, process, Role::Api)
        }
        Command::Worker { listen, process } => {
            run(cli.config.as_deref(), Some(listen), process, Role::Worker)
        }
    }
}

/// Loads the configuration with the flags over it and runs a process of `role`.
fn run(
    file: Option<&std::path::Path>,
    listen: Option<String>,
    process: ProcessArgs,
    role: Role,
) -> anyhow::Result<()> {
    let ProcessArgs {
        data_dir,
        log_json,
        workers,
    } = process;
    let mut overrides = serde_json::Map::new();
    if let Some(listen) = listen {
        overrides.insert("listen".into(), listen.into());
    }
    if let Some(dir) = data_dir {
        overrides.insert("data_dir".into(), dir.to_string_lossy().into_owned().into());
    }
    if log_json {
        overrides.insert("log_json".into(), true.into());
    }
    if let Some(workers) = workers {
        overrides.insert("queue".into(), serde_json::json!({ "workers": workers }));
    }
    let config = Config::load(file, overrides.into())?;
    trestle::init_logging(&config);
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?
        .block_on(serve(config, role))
}

async fn serve(config: Config, role: Role) -> anyhow::Result<()> {
    trestle::failpoint::validate().map_err(|e| anyhow::anyhow!("FAILPOINTS: {e}"))?;
    tracing::info!(config = %serde_json::to_string(&config.redacted())?, "starting trestle {}", env!("CARGO_PKG_VERSION"));
    let listener = tokio::net::TcpListener::bind(&config.listen).await?;
    let service = Service::start_as(config, role).await?;
    if let Some(key) = &service.new_admin_key {
        println!(
            "admin API key (shown once; also in {}): {key}",
            service
                .state
                .app
                .config
                .data_dir
                .join("admin.key")
                .display()
        );
    }
    let addr = listener.local_addr()?;
    println!("listening on http://{addr}");
    tracing::info!(%addr, "listening");
    let app = match role {
        Role::Api => service.router(),
        Role::Worker => service.worker_router(),
    };
    let shutting_down = service.state.shutting_down.clone();
    axum::serve(listener, app)
        .with_graceful_shutdown(async move {
            shutdown_signal().await;
            shutting_down.store(true, std::sync::atomic::Ordering::Relaxed);
            tracing::info!("shutting down: no new requests, running tasks get their grace period");
        })
        .await?;
    service.workers.shutdown().await;
    service.state.app.db.close().await;
    tracing::info!("stopped");
    Ok(())
}

async fn shutdown_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = signal(SignalKind::terminate()).expect("SIGTERM handler");
    tokio::select! {
        _ = term.recv() => {}
        _ = tokio::signal::ctrl_c() => {}
    }
}
