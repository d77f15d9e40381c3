//! `touchline serve` and `touchline token`: the dataset service and its bearer tokens.

use std::process::ExitCode;

use anyhow::Context as _;
use touchline_api::{Db, Role, Service};

use crate::Context;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, visible_alias = "listen", default_value = "127.0.0.1:8080")]
    addr: String,
    /// Database URL (`sqlite://FILE` or `postgres://USER:PASSWORD@HOST/DB`); default:
    /// `[service] database`, else SQLite in the service directory.
    #[arg(long, env = "TOUCHLINE_DATABASE")]
    database: Option<String>,
}

#[derive(Debug, clap::Args)]
pub struct WorkerArgs {
    /// Database URL of the service (PostgreSQL when workers run on several hosts).
    #[arg(long, env = "TOUCHLINE_DATABASE")]
    database: Option<String>,
    /// Jobs this worker runs at once (each ingest already uses every core).
    #[arg(long, default_value_t = 1)]
    runners: usize,
}

#[derive(Debug, clap::Subcommand)]
pub enum TokenCommand {
    /// Make a token and print it (once: only its hash is kept).
    Create {
        /// Its unique name (the audit log's actor).
        #[arg(long)]
        name: String,
        /// What it may do.
        #[arg(long, value_parser = parse_role)]
        role: Role,
        /// Database URL (as for `serve`).
        #[arg(long, env = "TOUCHLINE_DATABASE")]
        database: Option<String>,
    },
    /// Every token with its role and state (never the tokens).
    List {
        #[arg(long, env = "TOUCHLINE_DATABASE")]
        database: Option<String>,
    },
    /// Revoke the token NAME: requests with it get 401 from now on.
    Revoke {
        name: String,
        #[arg(long, env = "TOUCHLINE_DATABASE")]
        database: Option<String>,
    },
}

fn parse_role(s: &str) -> Result<Role, String> {
    s.parse()
}

fn database_url(context: &Context, explicit: Option<String>) -> String {
    explicit.unwrap_or_else(|| {
        context
            .config
            .service
            .database
            .clone()
            .unwrap_or_else(|| format!("sqlite://{}", context.service_dir().join("touchline.db").display()))
    })
}

async fn open_db(context: &Context, explicit: Option<String>) -> anyhow::Result<Db> {
    let url = database_url(context, explicit);
    if url.starts_with("sqlite:") {
        let dir = context.service_dir();
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    Ok(Db::connect(&url).await?)
}

pub async fn token(context: &Context, command: TokenCommand) -> anyhow::Result<ExitCode> {
    match command {
        TokenCommand::Create { name, role, database } => {
            let db = open_db(context, database).await?;
            let made = db.create_token(&name, role).await;
            let result = made
                .as_ref()
                .map_or_else(|e| touchline_store::error_line(e), |_| "ok".to_owned());
            db.audit("cli", "token.create", &format!("{name} ({role})"), &result)
                .await?;
            let made = made?;
            if context.json {
                println!("{}", serde_json::to_string(&made)?);
            } else {
                println!("{}", made.token);
                eprintln!(
                    "token {:?} ({}) made; it is shown only now: send it as `Authorization: Bearer <token>`",
                    made.name, made.role
                );
            }
        }
        TokenCommand::List { database } => {
            let db = open_db(context, database).await?;
            let tokens = db.tokens().await?;
            if context.json {
                println!("{}", serde_json::to_string_pretty(&tokens)?);
            } else {
                println!("{:<24} {:<9} {:<8}", "name", "role", "state");
                for t in tokens {
                    let state = if t.revoked_ms.is_some() { "revoked" } else { "live" };
                    println!("{:<24} {:<9} {:<8}", t.name, t.role, state);
                }
            }
        }
        TokenCommand::Revoke { name, database } => {
            let db = open_db(context, database).await?;
            let revoked = db.revoke_token(&name).await?;
            db.audit(
                "cli",
                "token.revoke",
                &name,
                if revoked { "ok" } else { "no such live token" },
            )
            .await?;
            if !revoked {
                anyhow::bail!("no live token named {name:?}");
            }
            if !context.json {
                println!("revoked {name}");
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The store (which must hold a version), the service directory and the service over them:
/// what `serve` and `worker` both start from.
async fn open_service(
    context: &Context,
    database: Option<String>,
) -> anyhow::Result<(touchline_store::Store, std::path::PathBuf, Service)> {
    let store = context.open_store().await?;
    store.latest_version().await?;
    let dir = context.service_dir();
    let url = database_url(context, database);
    let service = Service::open(
        store.clone(),
        dir.clone(),
        &url,
        context.config.service.clone(),
        context.config.ingest.clone(),
    )
    .await?;
    Ok((store, dir, service))
}

pub async fn serve(context: &Context, args: ServeArgs) -> anyhow::Result<ExitCode> {
    let (store, dir, service) = open_service(context, args.database).await?;
    let listener = tokio::net::TcpListener::bind(&args.addr)
        .await
        .with_context(|| format!("cannot listen on {}", args.addr))?;
    eprintln!(
        "serving {} on http://{} (database {}, files in {}); OpenAPI at /openapi.json, dashboard at /dashboard",
        store.location(),
        listener.local_addr()?,
        service.db().url(),
        dir.display()
    );
    if service.db().tokens().await?.is_empty() {
        eprintln!("no tokens yet: make one with `touchline token create --name NAME --role admin`");
    }
    touchline_api::serve(listener, service, shutdown_signal()).await?;
    eprintln!("stopped");
    Ok(ExitCode::SUCCESS)
}

/// `touchline worker`: runs the service's ingest jobs from its database, no HTTP. Any number
/// of workers on any number of hosts share one store and one database; a job whose worker
/// dies is taken over once its lease (`[service] job_lease_s`) lapses.
pub async fn worker(context: &Context, args: WorkerArgs) -> anyhow::Result<ExitCode> {
    let (store, dir, service) = open_service(context, args.database).await?;
    eprintln!(
        "worker over {} (database {}, files in {}): {} runner(s)",
        store.location(),
        service.db().url(),
        dir.display(),
        args.runners.max(1)
    );
    touchline_api::work(service, args.runners, shutdown_signal()).await;
    eprintln!("stopped");
    Ok(ExitCode::SUCCESS)
}

/// Ctrl-C or SIGTERM (what systemd and container runtimes send).
async fn shutdown_signal() {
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
        () = ctrl_c => {}
        () = term => {}
    }
}
