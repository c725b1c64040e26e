//! Serving the app on a TCP listener within the server's limits: `axum::serve` has no header
//! or idle timeout and no connection cap, and its graceful shutdown waits for every connection
//! however long it stalls, so the accept loop is here, on hyper's HTTP/1 connection.
//!
//! - **First-byte timeout**: a new connection must send its first byte within it (or within
//!   the header timeout, if that is shorter).
//! - **Header timeout**: a request's head must arrive within it, counted from its first byte.
//!   A client trickling a header a byte at a time is closed when it runs out, whatever it sends.
//! - **Idle timeout**: a kept-alive connection may wait this long for its next request (or for
//!   the client to read a response being written) before it is closed.
//! - **Request timeout** (in [`super::router`], [`super::WebConfig::request_timeout`]): from the
//!   head to the response, the body read included; beyond it the request gets 408 in the app's
//!   error shape.
//! - **Connection cap, signed-in first**: a connection is *trusted* once one of its requests
//!   carried a valid session cookie or bearer token (the sign-in extractors mark it, see
//!   [`mark_trusted`]). At most `max_connections` are served at once, and connections not
//!   (yet) trusted at most three quarters of them: when a new connection would pass either
//!   bound, an untrusted one that is not handling a request gives way — the oldest that never
//!   sent a byte first, then the oldest of the rest — and is closed. Only when none can is the
//!   new connection answered `503` with `Retry-After: 1` and the app's JSON error body, then
//!   closed (and past as many again waiting for that answer, the newest are closed
//!   unanswered). So idle or anonymous connections, however many and however fast they come
//!   back, never lock out a signed-in annotator; nothing counts connections per address (every
//!   client may share one, as on loopback or behind a proxy).
//! - **Host**: an HTTP/1.1 request without a `Host`, with two, or with one that is not a host
//!   name and optional port gets 400 ([`valid_host`]).
//! - **hyper's own refusals** (a head too large: 431, a URI too long: 414, a malformed
//!   request: 400), which hyper writes with an empty body before the app sees anything, go out
//!   in the app's error shape instead, with its default headers.
//! - **Graceful shutdown**: when `shutdown` resolves the listener closes at once, idle
//!   connections close, requests in flight finish; connections still open after the grace
//!   period (a half-sent header, a stalled body) are dropped.
//!
//! The timeouts are kept by [`Watched`], the connection's socket wrapper: it knows from the
//! service whether a request is being handled (no deadline then: the request timeout rules)
//! and otherwise fails the next read or write once the deadline has passed, which makes hyper
//! close the connection. It also spots a response hyper writes while no request is being
//! handled — one of its own refusals — and writes the app's instead.

use super::error::{self, AppError, ErrorBody};
use axum::Router;
use axum::body::Body;
use axum::extract::Request as AppRequest;
use axum::http::{HeaderMap, HeaderName, HeaderValue, Request, Response, StatusCode, header};
use axum::middleware::Next;
use hyper::body::Incoming;
use hyper_util::rt::TokioIo;
use std::collections::HashMap;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Notify, Semaphore, watch};
use tokio::task::JoinSet;
use tokio::time::{Instant, Sleep};
use tower::ServiceExt;

/// The connection-level limits of [`serve`] (the request timeout is the router's).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// A new connection must send its first byte within this (or the header timeout, if less).
    pub first_byte_timeout: Duration,
    /// A request head must be complete this long after its first byte.
    pub header_timeout: Duration,
    /// A kept-alive connection is closed after this long without a request.
    pub idle_timeout: Duration,
    /// Connections served at once (see the module docs for who gives way at the cap).
    pub max_connections: usize,
    /// How long a shutdown waits for open connections before dropping them.
    pub shutdown_grace: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            first_byte_timeout: Duration::from_secs(2),
            header_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(60),
            max_connections: 256,
            shutdown_grace: Duration::from_secs(10),
        }
    }
}

impl Limits {
    /// Connections not yet trusted served at once: three quarters of the cap (at least one), so
    /// a quarter stays for signed-in clients.
    pub fn max_untrusted(&self) -> usize {
        (self.max_connections - self.max_connections / 4).max(1)
    }
}

/// How a [`serve`] ended.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Stopped {
    /// Connections still open when the grace period ran out, dropped.
    pub dropped: usize,
}

/// What a connection's socket wrapper, its service, its task and the accept loop share.
struct Activity {
    /// Accept order.
    seq: u64,
    in_flight: AtomicUsize,
    answered: AtomicU64,
    /// Any byte received.
    spoke: AtomicBool,
    /// A request carried a valid session or token.
    trusted: AtomicBool,
    /// Chosen to give way; its task closes it.
    evicted: AtomicBool,
    evict: Notify,
}

impl Activity {
    fn new(seq: u64) -> Activity {
        Activity {
            seq,
            in_flight: AtomicUsize::new(0),
            answered: AtomicU64::new(0),
            spoke: AtomicBool::new(false),
            trusted: AtomicBool::new(false),
            evicted: AtomicBool::new(false),
            evict: Notify::new(),
        }
    }

    fn busy(&self) -> bool {
        self.in_flight.load(Ordering::Acquire) > 0
    }
}

/// The connection a request came in on, as the app sees it (a request extension): lets the
/// sign-in extractors mark it trusted ([`mark_trusted`]), and tells the app the request came
/// over the network (in-process calls have none).
#[derive(Clone)]
pub struct Connection(Arc<Activity>);

/// Marks the connection of a request as trusted: one of its requests carried a valid session
/// or token. Called by the sign-in extractors; nothing for an in-process request.
pub fn mark_trusted(extensions: &axum::http::Extensions) {
    if let Some(Connection(a)) = extensions.get::<Connection>() {
        a.trusted.store(true, Ordering::Relaxed);
    }
}

/// The open connections, for choosing who gives way at the cap.
#[derive(Default)]
struct Registry {
    open: HashMap<u64, Arc<Activity>>,
}

/// What the accept loop decides for a new connection.
enum Admission {
    Serve,
    Refuse,
}

impl Registry {
    /// Admits a new connection within `limits`, making an untrusted idle connection give way
    /// when a bound would be passed (see the module docs).
    fn admit(&mut self, limits: &Limits) -> Admission {
        let live = || {
            self.open
                .values()
                .filter(|a| !a.evicted.load(Ordering::Relaxed))
        };
        let total = live().count();
        let untrusted = live()
            .filter(|a| !a.trusted.load(Ordering::Relaxed))
            .count();
        if total < limits.max_connections && untrusted < limits.max_untrusted() {
            return Admission::Serve;
        }
        let victim = live()
            .filter(|a| !a.trusted.load(Ordering::Relaxed) && !a.busy())
            .min_by_key(|a| (a.spoke.load(Ordering::Relaxed), a.seq));
        match victim {
            Some(v) => {
                v.evicted.store(true, Ordering::Relaxed);
                v.evict.notify_one();
                Admission::Serve
            }
            None if total < limits.max_connections => Admission::Serve,
            None => Admission::Refuse,
        }
    }
}

/// Removes a connection from the registry when its task ends.
struct Registered {
    registry: Arc<Mutex<Registry>>,
    seq: u64,
}

impl Drop for Registered {
    fn drop(&mut self) {
        lock(&self.registry).open.remove(&self.seq);
    }
}

fn lock(r: &Mutex<Registry>) -> std::sync::MutexGuard<'_, Registry> {
    r.lock().unwrap_or_else(|p| p.into_inner())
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

/// Bytes of a request head kept to shape a refusal hyper makes (its path and `Accept`).
const HEAD_KEPT: usize = 2048;

/// A socket that enforces the timeouts and shapes hyper's own refusals (see the module docs).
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
    /// The start of the request head being read.
    head: Vec<u8>,
    /// Whether a response hyper writes by itself is replaced by the app's shape.
    shape_refusals: bool,
    /// The app's refusal being written in place of hyper's, and how much of it is out.
    refusal: Option<(Vec<u8>, usize)>,
}

impl Watched {
    fn new(inner: TcpStream, activity: Arc<Activity>, limits: &Limits, shape: bool) -> Watched {
        let first = limits.first_byte_timeout.min(limits.header_timeout);
        let deadline = Instant::now() + first;
        Watched {
            inner,
            activity,
            header_timeout: limits.header_timeout,
            idle_timeout: limits.idle_timeout,
            phase: Phase::Head,
            answered: 0,
            deadline,
            sleep: Box::pin(tokio::time::sleep_until(deadline)),
            head: Vec::new(),
            shape_refusals: shape,
            refusal: None,
        }
    }

    fn busy(&self) -> bool {
        self.activity.busy()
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

    fn moved_in(&mut self, bytes: &[u8]) {
        self.catch_up();
        if !self.activity.spoke.load(Ordering::Relaxed) {
            self.activity.spoke.store(true, Ordering::Relaxed);
            // The first byte: from now on the header timeout rules.
            self.deadline = Instant::now() + self.header_timeout;
        }
        if self.busy() {
            return;
        }
        match self.phase {
            // The first byte of a request: its head must be complete in time.
            Phase::Idle => {
                self.phase = Phase::Head;
                self.deadline = Instant::now() + self.header_timeout;
                self.head.clear();
            }
            // More of the head: the deadline stays where the first byte put it.
            Phase::Head => {}
        }
        let room = HEAD_KEPT.saturating_sub(self.head.len());
        self.head.extend_from_slice(&bytes[..bytes.len().min(room)]);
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

    /// Whether `first` (the start of what hyper writes now) is a response of hyper's own: the
    /// head of a request is being read and none is being handled or was answered since.
    fn hypers_own(&mut self, first: &[u8]) -> Option<StatusCode> {
        if !self.shape_refusals || self.refusal.is_some() {
            return None;
        }
        self.catch_up();
        if self.phase != Phase::Head || self.busy() || !first.starts_with(b"HTTP/1.") {
            return None;
        }
        let code = std::str::from_utf8(first.get(9..12)?).ok()?.parse().ok()?;
        StatusCode::from_u16(code)
            .ok()
            .filter(|s| s.is_client_error() || s.is_server_error())
    }

    /// Writes out what is left of the app's refusal.
    fn drain(&mut self, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        while let Some((bytes, at)) = &mut self.refusal {
            if *at >= bytes.len() {
                return Poll::Ready(Ok(()));
            }
            match Pin::new(&mut self.inner).poll_write(cx, &bytes[*at..]) {
                Poll::Ready(Ok(0)) => return Poll::Ready(Err(io::ErrorKind::WriteZero.into())),
                Poll::Ready(Ok(n)) => *at += n,
                Poll::Ready(Err(e)) => return Poll::Ready(Err(e)),
                Poll::Pending => return self.stalled(cx).map(Err),
            }
        }
        Poll::Ready(Ok(()))
    }

    /// In place of hyper's response with `status` (`total` bytes of it): queues the app's and
    /// writes what it can now. hyper is told its bytes went out; it closes the connection next,
    /// and flushing or shutting down first writes the rest of ours.
    fn replace(
        &mut self,
        cx: &mut Context<'_>,
        status: StatusCode,
        total: usize,
    ) -> Poll<io::Result<usize>> {
        self.refusal = Some((shaped_refusal(status, &self.head), 0));
        match self.drain(cx) {
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            _ => Poll::Ready(Ok(total)),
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
                    self.moved_in(&buf.filled()[before..]);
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
        if self.refusal.is_some() {
            // The rest of hyper's refusal: ours goes out instead.
            return match self.drain(cx) {
                Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
                _ => Poll::Ready(Ok(buf.len())),
            };
        }
        if let Some(status) = self.hypers_own(buf) {
            return self.replace(cx, status, buf.len());
        }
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
        let total: usize = bufs.iter().map(|b| b.len()).sum();
        if self.refusal.is_some() {
            return match self.drain(cx) {
                Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
                _ => Poll::Ready(Ok(total)),
            };
        }
        let first = bufs
            .iter()
            .find(|b| !b.is_empty())
            .map_or(&[][..], |b| &b[..]);
        if let Some(status) = self.hypers_own(first) {
            return self.replace(cx, status, total);
        }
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
        if self.refusal.is_some() {
            std::task::ready!(self.drain(cx))?;
        }
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        if self.refusal.is_some() {
            std::task::ready!(self.drain(cx))?;
        }
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// The app's answer in place of a refusal hyper made itself (`status`), shaped as the request
/// would have been answered: JSON for `/api` or a script asking for JSON, else the error page
/// (judged from the start of the request's head, `head`), with the app's default headers.
fn shaped_refusal(status: StatusCode, head: &[u8]) -> Vec<u8> {
    let text = String::from_utf8_lossy(head);
    let mut lines = text.split("\r\n");
    let path = lines
        .next()
        .and_then(|l| l.split(' ').nth(1))
        .unwrap_or("/");
    let mut headers = HeaderMap::new();
    for l in lines {
        if let Some((k, v)) = l.split_once(':') {
            if let (Ok(k), Ok(v)) = (
                HeaderName::try_from(k.trim()),
                HeaderValue::try_from(v.trim()),
            ) {
                headers.append(k, v);
            }
        }
    }
    let message = match status {
        StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE => {
            "the request's head is too large: at most 100 header fields of about 400 KiB in all"
        }
        StatusCode::URI_TOO_LONG => "the request's URI is too long",
        StatusCode::BAD_REQUEST => "malformed HTTP request",
        _ => status.canonical_reason().unwrap_or("refused"),
    };
    let res = error::shaped(
        AppError::Refused {
            status,
            message: message.to_string(),
        },
        error::answers_json(path, &headers),
    );
    let (parts, body) = res.into_parts();
    let body = ready_bytes(body);
    let mut out = format!(
        "HTTP/1.1 {} {}\r\n",
        status.as_u16(),
        status.canonical_reason().unwrap_or("")
    );
    let content_type = parts
        .headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("application/json");
    out.push_str(&format!(
        "content-type: {content_type}\r\ncontent-length: {}\r\nconnection: close\r\n",
        body.len()
    ));
    for (k, v) in super::DEFAULT_HEADERS {
        out.push_str(&format!("{k}: {v}\r\n"));
    }
    out.push_str("\r\n");
    let mut bytes = out.into_bytes();
    bytes.extend_from_slice(&body);
    bytes
}

/// The bytes of a body already in memory (the app's error answers are), read without a
/// runtime: its first poll is ready.
fn ready_bytes(body: Body) -> Vec<u8> {
    let mut read = std::pin::pin!(axum::body::to_bytes(body, 1 << 20));
    let mut cx = Context::from_waker(std::task::Waker::noop());
    match read.as_mut().poll(&mut cx) {
        Poll::Ready(Ok(b)) => b.to_vec(),
        _ => Vec::new(),
    }
}

/// A `Host` value or a URL's authority: a host name (letters, digits, `-`, `.`, `_`), an IPv4
/// address or a bracketed IPv6 address, and an optional port; the host lowercased and the
/// port.
///
/// ```
/// use ptp_calib::web::server::parse_host;
/// assert_eq!(parse_host("Calib.Example.org:8080"), Some(("calib.example.org".into(), Some(8080))));
/// assert_eq!(parse_host("[::1]"), Some(("[::1]".into(), None)));
/// for bad in ["", "a b", "a:99999", "a:", "user@host", "a/b", "[::1", "[x]:80", ":80"] {
///     assert_eq!(parse_host(bad), None, "{bad}");
/// }
/// ```
pub fn parse_host(s: &str) -> Option<(String, Option<u16>)> {
    let port = |p: &str| -> Option<u16> {
        if p.is_empty() || p.len() > 5 || !p.bytes().all(|b| b.is_ascii_digit()) {
            return None;
        }
        p.parse().ok()
    };
    if let Some(rest) = s.strip_prefix('[') {
        let (v6, after) = rest.split_once(']')?;
        v6.parse::<std::net::Ipv6Addr>().ok()?;
        let p = match after {
            "" => None,
            a => Some(port(a.strip_prefix(':')?)?),
        };
        return Some((format!("[{}]", v6.to_ascii_lowercase()), p));
    }
    let (host, p) = match s.rsplit_once(':') {
        Some((h, p)) => (h, Some(port(p)?)),
        None => (s, None),
    };
    let ok = !host.is_empty()
        && host.len() <= 253
        && host
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'.' | b'_'));
    ok.then(|| (host.to_ascii_lowercase(), p))
}

/// Why a request's `Host` is refused (`None`: it is fine). An HTTP/1.1 request must carry
/// exactly one, and any must be a host name with an optional port.
fn host_problem(version: axum::http::Version, headers: &HeaderMap) -> Option<String> {
    let hosts: Vec<&HeaderValue> = headers.get_all(header::HOST).iter().collect();
    match hosts.as_slice() {
        [] if version == axum::http::Version::HTTP_11 => {
            Some("an HTTP/1.1 request must carry a Host header".into())
        }
        [] => None,
        [one] => match one.to_str().ok().and_then(parse_host) {
            Some(_) => None,
            None => Some(format!(
                "Host {:?} is not a host name with an optional port",
                String::from_utf8_lossy(one.as_bytes())
            )),
        },
        many => Some(format!(
            "a request carries one Host header, this one {}",
            many.len()
        )),
    }
}

/// Middleware refusing, with 400 in the request's shape, a request that came over a connection
/// with a missing, repeated or malformed `Host` (see [`host_problem`]); in-process requests
/// (tests, benches) are not checked.
pub async fn valid_host(req: AppRequest, next: Next) -> axum::response::Response {
    if req.extensions().get::<Connection>().is_some() {
        if let Some(problem) = host_problem(req.version(), req.headers()) {
            let json = error::answers_json(req.uri().path(), req.headers());
            return error::shaped(AppError::BadRequest(problem), json);
        }
    }
    next.run(req).await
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
    let registry = Arc::new(Mutex::new(Registry::default()));
    // Connections waiting for their 503: as many as the cap at most.
    let refusals = Arc::new(Semaphore::new(limits.max_connections));
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut tasks = JoinSet::new();
    let mut shutdown = std::pin::pin!(shutdown);
    let mut seq = 0u64;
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
        seq += 1;
        let activity = Arc::new(Activity::new(seq));
        let admitted = {
            let mut r = lock(&registry);
            match r.admit(&limits) {
                Admission::Serve => {
                    r.open.insert(seq, activity.clone());
                    true
                }
                Admission::Refuse => false,
            }
        };
        if !admitted {
            if let Ok(refusal) = refusals.clone().try_acquire_owned() {
                let quick = Limits {
                    header_timeout: limits.header_timeout.min(Duration::from_secs(2)),
                    idle_timeout: Duration::from_secs(1),
                    ..limits
                };
                let max = limits.max_connections;
                let io = TokioIo::new(Watched::new(stream, activity, &quick, false));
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
        }
        let registered = Registered {
            registry: registry.clone(),
            seq,
        };
        let io = TokioIo::new(Watched::new(stream, activity.clone(), &limits, true));
        let app = app.clone();
        let served = activity.clone();
        let service = hyper::service::service_fn(move |req: Request<Incoming>| {
            let guard = InFlight::begin(&served);
            let app = app.clone();
            let mut req = req.map(Body::new);
            req.extensions_mut().insert(Connection(served.clone()));
            async move {
                let res = app.oneshot(req).await;
                drop(guard);
                res
            }
        });
        let conn = hyper::server::conn::http1::Builder::new()
            .keep_alive(true)
            .serve_connection(io, service);
        let mut stop = stop_rx.clone();
        tasks.spawn(async move {
            let _registered = registered;
            let mut conn = std::pin::pin!(conn);
            let mut closing = false;
            loop {
                tokio::select! {
                    r = conn.as_mut() => {
                        if let Err(e) = r {
                            tracing::debug!("connection closed: {e}");
                        }
                        break;
                    }
                    () = activity.evict.notified(), if !closing => {
                        // Giving way: closed at once, unless a request began meanwhile (then
                        // after its answer).
                        if !activity.busy() {
                            break;
                        }
                        conn.as_mut().graceful_shutdown();
                        closing = true;
                    }
                    _ = stop.changed(), if !closing => {
                        conn.as_mut().graceful_shutdown();
                        closing = true;
                    }
                }
            }
        });
    }
    // Stop accepting at once: new connections are refused from here on.
    drop(listener);
    let open = tasks.len();
    tracing::info!(
        open,
        grace_s = limits.shutdown_grace.as_secs_f64(),
        "shutting down: no new connections; finishing requests in flight"
    );
    let _ = stop_tx.send(true);
    let dropped = tokio::select! {
        () = async { while tasks.join_next().await.is_some() {} } => 0,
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

    /// A request whose client goes away is dropped, with everything it was waiting for (a
    /// grid's colouring, say): the server does not work on for nobody.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_request_whose_client_leaves_is_dropped() {
        use std::io::Write;
        struct Flag(Arc<AtomicBool>);
        impl Drop for Flag {
            fn drop(&mut self) {
                self.0.store(true, Ordering::Relaxed);
            }
        }
        let (started, dropped) = (
            Arc::new(AtomicBool::new(false)),
            Arc::new(AtomicBool::new(false)),
        );
        let (s2, d2) = (started.clone(), dropped.clone());
        let app = Router::new().route(
            "/slow",
            axum::routing::get(move || {
                let (s2, d2) = (s2.clone(), d2.clone());
                async move {
                    let _flag = Flag(d2);
                    s2.store(true, Ordering::Relaxed);
                    std::future::pending::<()>().await;
                }
            }),
        );
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve(listener, app, Limits::default(), async move {
            let _ = stopped.await;
        }));
        let client = std::thread::spawn(move || {
            let mut s = std::net::TcpStream::connect(addr).unwrap();
            s.write_all(b"GET /slow HTTP/1.1\r\nHost: x\r\n\r\n")
                .unwrap();
            s
        });
        let t = std::time::Instant::now();
        while !started.load(Ordering::Relaxed) {
            assert!(
                t.elapsed() < Duration::from_secs(10),
                "the handler never ran"
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        assert!(!dropped.load(Ordering::Relaxed));
        drop(client.join().unwrap());
        let t = std::time::Instant::now();
        while !dropped.load(Ordering::Relaxed) {
            assert!(
                t.elapsed() < Duration::from_secs(5),
                "the handler ran on after its client left"
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let _ = stop.send(());
        let _ = server.await;
    }

    /// Who gives way at the cap: an untrusted idle connection, the oldest silent one first;
    /// never a trusted one or one handling a request.
    #[test]
    fn untrusted_idle_connections_give_way_silent_first() {
        let limits = Limits {
            max_connections: 4,
            ..Limits::default()
        };
        assert_eq!(limits.max_untrusted(), 3);
        let mut r = Registry::default();
        let conn = |r: &mut Registry, seq: u64, spoke: bool, trusted: bool, busy: bool| {
            let a = Arc::new(Activity::new(seq));
            a.spoke.store(spoke, Ordering::Relaxed);
            a.trusted.store(trusted, Ordering::Relaxed);
            a.in_flight.store(usize::from(busy), Ordering::Relaxed);
            r.open.insert(seq, a.clone());
            a
        };
        let spoke = conn(&mut r, 2, true, false, false);
        let silent = conn(&mut r, 3, false, false, false);
        let later = conn(&mut r, 8, true, false, false);
        // Three untrusted is their bound (below the cap): a new one makes the silent one give
        // way, although it is not the oldest.
        assert!(matches!(r.admit(&limits), Admission::Serve));
        assert!(silent.evicted.load(Ordering::Relaxed));
        assert!(!spoke.evicted.load(Ordering::Relaxed) && !later.evicted.load(Ordering::Relaxed));
        r.open.remove(&3);
        let trusted = conn(&mut r, 1, true, true, false);
        let busy = conn(&mut r, 4, true, false, true);
        // At the cap (4 live): the oldest idle untrusted one gives way, never the busy one or
        // the trusted one.
        assert!(matches!(r.admit(&limits), Admission::Serve));
        assert!(spoke.evicted.load(Ordering::Relaxed));
        assert!(!busy.evicted.load(Ordering::Relaxed) && !trusted.evicted.load(Ordering::Relaxed));
        r.open.remove(&2);
        r.open.remove(&8);
        conn(&mut r, 6, true, true, false);
        conn(&mut r, 7, true, true, false);
        // Three trusted and one busy at the cap: nobody can give way.
        assert!(matches!(r.admit(&limits), Admission::Refuse));
        assert!(!trusted.evicted.load(Ordering::Relaxed) && !busy.evicted.load(Ordering::Relaxed));
        // Below the cap and the untrusted bound, anyone is served.
        r.open.remove(&6);
        assert!(matches!(r.admit(&limits), Admission::Serve));
    }

    #[test]
    fn hosts_and_their_problems() {
        use axum::http::Version;
        let h = |vals: &[&str]| {
            let mut m = HeaderMap::new();
            for v in vals {
                m.append(header::HOST, HeaderValue::from_str(v).unwrap());
            }
            m
        };
        assert_eq!(
            host_problem(Version::HTTP_11, &h(&["127.0.0.1:8080"])),
            None
        );
        assert_eq!(host_problem(Version::HTTP_11, &h(&["[::1]:80"])), None);
        assert_eq!(host_problem(Version::HTTP_10, &h(&[])), None);
        assert!(
            host_problem(Version::HTTP_11, &h(&[]))
                .unwrap()
                .contains("must carry")
        );
        assert!(
            host_problem(Version::HTTP_10, &h(&["a b"]))
                .unwrap()
                .contains("not a host")
        );
        assert!(
            host_problem(Version::HTTP_11, &h(&["a", "b"]))
                .unwrap()
                .contains("this one 2")
        );
    }

    #[test]
    fn a_refusal_hyper_makes_is_shaped_as_the_request_would_be() {
        let api = shaped_refusal(
            StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE,
            b"GET /api/next HTTP/1.1\r\nHost: x\r\nX-1: y",
        );
        let text = String::from_utf8(api).unwrap();
        assert!(
            text.starts_with("HTTP/1.1 431 Request Header Fields Too Large\r\n"),
            "{text}"
        );
        assert!(
            text.contains("content-type: application/json\r\n"),
            "{text}"
        );
        assert!(text.contains("cache-control: no-store\r\n"), "{text}");
        let body = &text[text.find("\r\n\r\n").unwrap() + 4..];
        let v: serde_json::Value = serde_json::from_str(body).unwrap();
        assert!(v["error"].as_str().unwrap().contains("too large"), "{v}");
        assert!(text.contains(&format!("content-length: {}\r\n", body.len())));
        // A script asking for JSON on a page route gets JSON; a page, the error page.
        let script = String::from_utf8(shaped_refusal(
            StatusCode::BAD_REQUEST,
            b"POST /steps/3 HTTP/1.1\r\nAccept: application/json\r\n",
        ))
        .unwrap();
        assert!(
            script.contains("content-type: application/json"),
            "{script}"
        );
        let page =
            String::from_utf8(shaped_refusal(StatusCode::URI_TOO_LONG, b"GET /steps/99")).unwrap();
        assert!(page.contains("content-type: text/html"), "{page}");
        assert!(page.contains("<h1>414</h1>"), "{page}");
    }

    #[test]
    fn the_503_is_the_app_error_body() {
        let r = over_capacity(7);
        assert_eq!(r.status(), StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(r.headers()[header::RETRY_AFTER], "1");
        assert_eq!(r.headers()[header::CONTENT_TYPE], "application/json");
    }
}
