//! The accept loop: axum's own `serve` without its two gaps for a service on a lab network.
//! It sets no timer, so hyper's header read timeout never runs and a client that sends half a
//! request line (or holds an idle keep-alive connection) keeps its socket for as long as it
//! likes; and it accepts without bound, so such clients only stop at the process's file
//! descriptors. Here each connection has `header_timeout_s` to send its request head (hyper
//! starts that clock when it begins waiting for a head, so it is also the idle keep-alive
//! timeout), and at most `max_connections` are open: past that, new ones wait in the
//! listener's backlog until one closes.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto::Builder;
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio::sync::{Semaphore, watch};

/// How long a connection may take to send a request head, and how many may be open.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ConnectionLimits {
    pub(crate) header_timeout: Duration,
    pub(crate) max_connections: usize,
}

/// Serves `app` on `listener` until `stop` resolves; then stops accepting, asks every open
/// connection to finish its request in flight and close, and returns once all have.
pub(crate) async fn serve_connections(
    listener: TcpListener,
    app: axum::Router,
    limits: ConnectionLimits,
    stop: impl Future<Output = ()>,
) {
    let mut builder = Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_timeout);
    builder.http2().timer(TokioTimer::new());
    let slots = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    // Dropped on stop: each connection sees `closed()` and shuts down gracefully.
    let (stop_tx, stop_rx) = watch::channel(());
    // Each connection holds a receiver; `closed()` resolves once all are gone.
    let (done_tx, done_rx) = watch::channel(());
    let mut stop = std::pin::pin!(stop);
    loop {
        let permit = tokio::select! {
            permit = slots.clone().acquire_owned() => match permit {
                Ok(permit) => permit,
                Err(_) => break,
            },
            () = &mut stop => break,
        };
        let stream = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(error) => {
                    accept_failed(&error).await;
                    continue;
                }
            },
            () = &mut stop => break,
        };
        // Small answers (healthz, JSON) go out at once rather than after Nagle's delay.
        let _ = stream.set_nodelay(true);
        let builder = builder.clone();
        let service = TowerToHyperService::new(app.clone());
        let mut stopping = stop_rx.clone();
        let done = done_rx.clone();
        tokio::spawn(async move {
            let mut connection = std::pin::pin!(builder.serve_connection_with_upgrades(TokioIo::new(stream), service));
            let mut asked = false;
            loop {
                tokio::select! {
                    // A client that went away or never sent its head ends here; nothing to do.
                    _ = connection.as_mut() => break,
                    changed = stopping.changed(), if !asked => {
                        if changed.is_err() {
                            asked = true;
                            connection.as_mut().graceful_shutdown();
                        }
                    }
                }
            }
            drop(permit);
            drop(done);
        });
    }
    drop(listener);
    drop(stop_tx);
    drop(done_rx);
    done_tx.closed().await;
}

/// A failed accept: one connection's trouble is skipped; a process out of file descriptors
/// (or another resource) waits a moment instead of spinning on the same error.
async fn accept_failed(error: &std::io::Error) {
    use std::io::ErrorKind;
    if matches!(
        error.kind(),
        ErrorKind::ConnectionRefused | ErrorKind::ConnectionAborted | ErrorKind::ConnectionReset
    ) {
        return;
    }
    tracing::warn!(error = %error, "accepting a connection failed; retrying in 50 ms");
    tokio::time::sleep(Duration::from_millis(50)).await;
}
