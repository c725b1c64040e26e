//! Serving the app on a TCP listener within the server's limits (issue 13 #5): `axum::serve`
//! has no header or idle timeout and no connection cap, and its graceful shutdown waits for
//! every connection however long it stalls, so the accept loop is here, on hyper's HTTP/1
//! connection and hyper-util's graceful shutdown.
//!
//! - **Header timeout**: a request's head must arrive within it, counted from its first byte
//!   (a new connection: from the moment it is accepted). A client trickling a header a byte at
//!   a time is closed when it runs out, whatever it sends.
//! - **Idle timeout**: a kept-alive connection may wait this long for its next request (or for
//!   the client to read a response being written) before it is closed.
//! - **Request timeout** (in [`super::router`], see [`super::AppState::with_request_timeout`]):
//!   from the head to the response, the body read included; beyond it the request gets 408 in
//!   the app's error shape.
//! - **Connection cap**: at most `max_connections` connections are served at once; one beyond
//!   is answered `503` with `Retry-After: 1` and the app's JSON error body, then closed (and past
//!   as many again waiting for that answer, the newest are closed unanswered).
//! - **Graceful shutdown**: when `shutdown` resolves the listener closes at once, idle
//!   connections close, requests in flight finish; connections still open after the grace
//!   period (a half-sent header, a stalled body) are dropped.
//!
//! Both timeouts are kept by [`Watched`], the connection's socket wrapper: it knows from the
//! service whether a request is being handled (no deadline then: the request timeout rules)
//! and otherwise fails the next read or write once the deadline has passed, which makes hyper
//! close the connection.

use super::error::ErrorBody;
use axum::Router;
use axum::body::Body;
use axum::http::{Request, Response, StatusCode, header};
use hyper::body::Incoming;
use hyper_util::rt::TokioIo;
use hyper_util::server::graceful::GracefulShutdown;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;
use tokio::task::JoinSet;
use tokio::time::{Instant, Sleep};
use tower::ServiceExt;

/// The connection-level limits of [`serve`] (the request timeout is the router's).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// A request head must be complete this long after its first byte.
    pub header_timeout: Duration,
    /// A kept-alive connection is closed after this long without a request.
    pub idle_timeout: Duration,
    /// Connections served at once; one beyond gets 503.
    pub max_connections: usize,
    /// How long a shutdown waits for open connections before dropping them.
    pub shutdown_grace: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            header_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(60),
            max_connections: 256,
            shutdown_grace: Duration::from_secs(10),
        }
    }
}

/// How a [`serve`] ended.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Stopped {
    /// Connections still open when the grace period ran out, dropped.
    pub dropped: usize,
}

/// What a connection's socket wrapper and its service share: whether a request is being
/// handled, and how many have been answered.
#[derive(Default)]
struct Activity {
    in_flight: AtomicUsize,
    answered: AtomicU64,
}

/// Marks a request in flight until dropped (also when its future is dropped unfinished).
struct InFlight(Arc<Activity>);

impl InFlight {
    fn begin(a: &Arc<Activity>) -> InFlight {
        a.in_flight.fetch_add(1, Ordering::AcqRel);
        InFlight(a.clone())
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.answered.fetch_add(1, Ordering::AcqRel);
        self.0.in_flight.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Where a connection is between requests.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Waiting for (the rest of) a request head: deadline from its first byte.
    Head,
    /// Between requests, or writing a response: deadline from the last byte moved.
    Idle,
}

/// A socket that enforces the header and idle timeouts (see the module docs).
struct Watched {
    inner: TcpStream,
    activity: Arc<Activity>,
    header_timeout: Duration,
    idle_timeout: Duration,
    phase: Phase,
    /// Answers seen: a new one starts the idle phase.
    answered: u64,
    deadline: Instant,
    sleep: Pin<Box<Sleep>>,
}

impl Watched {
    fn new(inner: TcpStream, activity: Arc<Activity>, limits: &Limits) -> Watched {
        let deadline = Instant::now() + limits.header_timeout;
        Watched {
            inner,
            activity,
            header_timeout: limits.header_timeout,
            idle_timeout: limits.idle_timeout,
            phase: Phase::Head,
            answered: 0,
            deadline,
            sleep: Box::pin(tokio::time::sleep_until(deadline)),
        }
    }

    fn busy(&self) -> bool {
        self.activity.in_flight.load(Ordering::Acquire) > 0
    }

    /// A response was finished since the last look: the connection is idle from now.
    fn catch_up(&mut self) {
        let answered = self.activity.answered.load(Ordering::Acquire);
        if answered != self.answered {
            self.answered = answered;
            self.phase = Phase::Idle;
            self.deadline = Instant::now() + self.idle_timeout;
        }
    }

    fn moved_in(&mut self) {
        self.catch_up();
        if self.busy() {
            return;
        }
        match self.phase {
            // The first byte of a request: its head must be complete in time.
            Phase::Idle => {
                self.phase = Phase::Head;
                self.deadline = Instant::now() + self.header_timeout;
            }
            // More of the head: the deadline stays where the first byte put it.
            Phase::Head => {}
        }
    }

    /// Bytes of a response went out. The idle deadline moves, and the task is made to wake at
    /// it: once the response is written hyper waits for the socket to become readable, and
    /// the last read it polled (while the request was handled) set no deadline.
    fn moved_out(&mut self, cx: &mut Context<'_>) {
        self.catch_up();
        if self.phase == Phase::Idle {
            self.deadline = Instant::now() + self.idle_timeout;
        }
        if !self.busy() {
            self.sleep.as_mut().reset(self.deadline);
            if self.sleep.as_mut().poll(cx).is_ready() {
                cx.waker().wake_by_ref();
            }
        }
    }

    /// The socket has nothing to move now: time out if the deadline has passed, else make
    /// sure this task is woken at the deadline.
    fn stalled(&mut self, cx: &mut Context<'_>) -> Poll<io::Error> {
        self.catch_up();
        if self.busy() {
            return Poll::Pending;
        }
        if self.sleep.deadline() != self.deadline {
            self.sleep.as_mut().reset(self.deadline);
        }
        match self.sleep.as_mut().poll(cx) {
            Poll::Ready(()) => Poll::Ready(io::Error::new(
                io::ErrorKind::TimedOut,
                match self.phase {
                    Phase::Head => "request head not received within the header timeout",
                    Phase::Idle => "connection idle beyond the idle timeout",
                },
            )),
            Poll::Pending => Poll::Pending,
        }
    }
}

impl AsyncRead for Watched {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        match Pin::new(&mut self.inner).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                if buf.filled().len() > before {
                    self.moved_in();
                }
                Poll::Ready(Ok(()))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => self.stalled(cx).map(Err),
        }
    }
}

impl AsyncWrite for Watched {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        match Pin::new(&mut self.inner).poll_write(cx, buf) {
            Poll::Ready(Ok(n)) => {
                self.moved_out(cx);
                Poll::Ready(Ok(n))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => self.stalled(cx).map(Err),
        }
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        match Pin::new(&mut self.inner).poll_write_vectored(cx, bufs) {
            Poll::Ready(Ok(n)) => {
                self.moved_out(cx);
                Poll::Ready(Ok(n))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => self.stalled(cx).map(Err),
        }
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// The answer to a connection beyond the cap.
fn over_capacity(max: usize) -> Response<Body> {
    let body = ErrorBody {
        error: format!(
            "the server is serving its limit of {max} connections; try again in a moment"
        ),
        field: None,
    };
    Response::builder()
        .status(StatusCode::SERVICE_UNAVAILABLE)
        .header(header::CONTENT_TYPE, "application/json")
        .header(header::RETRY_AFTER, "1")
        .header(header::CONNECTION, "close")
        .body(Body::from(
            serde_json::to_vec(&body).expect("an error body serialises"),
        ))
        .expect("a valid response")
}

/// Serves `app` on `listener` within `limits` until `shutdown` resolves, then shuts down
/// gracefully (see the module docs).
pub async fn serve(
    listener: TcpListener,
    app: Router,
    limits: Limits,
    shutdown: impl Future<Output = ()>,
) -> Stopped {
    let permits = Arc::new(Semaphore::new(limits.max_connections));
    // Connections waiting for their 503: as many again at most.
    let refusals = Arc::new(Semaphore::new(limits.max_connections));
    let graceful = GracefulShutdown::new();
    let mut tasks = JoinSet::new();
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let (stream, _) = tokio::select! {
            biased;
            () = &mut shutdown => break,
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    accept_failed(e).await;
                    continue;
                }
            },
        };
        // Reap finished connection tasks as we go, so the set stays the size of the open ones.
        while tasks.try_join_next().is_some() {}
        let _ = stream.set_nodelay(true);
        let Ok(permit) = permits.clone().try_acquire_owned() else {
            if let Ok(refusal) = refusals.clone().try_acquire_owned() {
                let quick = Limits {
                    header_timeout: limits.header_timeout.min(Duration::from_secs(2)),
                    idle_timeout: Duration::from_secs(1),
                    ..limits
                };
                let max = limits.max_connections;
                let io = TokioIo::new(Watched::new(stream, Arc::default(), &quick));
                let conn = hyper::server::conn::http1::Builder::new()
                    .keep_alive(false)
                    .serve_connection(
                        io,
                        hyper::service::service_fn(move |_: Request<Incoming>| async move {
                            Ok::<_, std::convert::Infallible>(over_capacity(max))
                        }),
                    );
                tasks.spawn(async move {
                    let _refusal = refusal;
                    let _ = conn.await;
                });
            }
            continue;
        };
        let activity = Arc::new(Activity::default());
        let io = TokioIo::new(Watched::new(stream, activity.clone(), &limits));
        let app = app.clone();
        let service = hyper::service::service_fn(move |req: Request<Incoming>| {
            let guard = InFlight::begin(&activity);
            let app = app.clone();
            async move {
                let res = app.oneshot(req.map(Body::new)).await;
                drop(guard);
                res
            }
        });
        let conn = hyper::server::conn::http1::Builder::new()
            .keep_alive(true)
            .serve_connection(io, service);
        let conn = graceful.watch(conn);
        tasks.spawn(async move {
            let _permit = permit;
            if let Err(e) = conn.await {
                tracing::debug!("connection closed: {e}");
            }
        });
    }
    // Stop accepting at once: new connections are refused from here on.
    drop(listener);
    let open = graceful.count();
    tracing::info!(
        open,
        grace_s = limits.shutdown_grace.as_secs_f64(),
        "shutting down: no new connections; finishing requests in flight"
    );
    let dropped = tokio::select! {
        () = graceful.shutdown() => 0,
        () = tokio::time::sleep(limits.shutdown_grace) => {
            let n = tasks.len();
            tracing::warn!(connections = n, "grace period over: dropping connections still open");
            n
        }
    };
    tasks.shutdown().await;
    Stopped { dropped }
}

/// An accept error: a connection that went away before it was accepted is nothing; running out
/// of file descriptors (or another resource) is logged and waited out, so connections closing
/// meanwhile free what the next accept needs.
async fn accept_failed(e: io::Error) {
    if matches!(
        e.kind(),
        io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::ConnectionRefused
    ) {
        return;
    }
    tracing::error!("accept failed: {e}");
    tokio::time::sleep(Duration::from_millis(200)).await;
}

/// Connections the process can hold: the cap must leave file descriptors for the database,
/// images and the listener. Raises the soft `RLIMIT_NOFILE` towards the hard one when the cap
/// needs it, and returns the cap that fits (with a note when it had to be lowered).
pub fn fit_to_file_limit(max_connections: usize) -> (usize, Option<String>) {
    /// File descriptors kept for everything but connections.
    const RESERVE: u64 = 64;
    #[cfg(unix)]
    {
        let mut lim = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: getrlimit/setrlimit only read and write the struct passed.
        if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } != 0 {
            return (max_connections, None);
        }
        // Each connection beyond the cap also holds a descriptor while it gets its 503.
        let needed = (max_connections as u64).saturating_mul(2) + RESERVE;
        if lim.rlim_cur < needed && lim.rlim_cur < lim.rlim_max {
            let raised = libc::rlimit {
                rlim_cur: needed.min(lim.rlim_max),
                rlim_max: lim.rlim_max,
            };
            // SAFETY: as above.
            if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } == 0 {
                lim.rlim_cur = raised.rlim_cur;
            }
        }
        if lim.rlim_cur < needed {
            let fits = (lim.rlim_cur.saturating_sub(RESERVE) / 2).max(1) as usize;
            return (
                fits,
                Some(format!(
                    "--max-connections {max_connections} lowered to {fits}: the file descriptor \
                     limit is {} (ulimit -n)",
                    lim.rlim_cur
                )),
            );
        }
        (max_connections, None)
    }
    #[cfg(not(unix))]
    {
        (max_connections, None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cap_fits_the_file_limit() {
        let (n, note) = fit_to_file_limit(4);
        assert_eq!((n, note), (4, None));
        let (n, note) = fit_to_file_limit(usize::MAX / 4);
        assert!(n < usize::MAX / 4);
        assert!(note.unwrap().contains("lowered"));
    }

    #[test]
    fn the_503_is_the_app_error_body() {
        let r = over_capacity(7);
        assert_eq!(r.status(), StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(r.headers()[header::RETRY_AFTER], "1");
        assert_eq!(r.headers()[header::CONTENT_TYPE], "application/json");
    }
}
