//! Headless Chromium driven over WebDriver, for the dashboard's pages and for Rerun's own web
//! viewer opening a recording (`assert_every_view_draws`).

use std::path::{Path, PathBuf};
use std::process::Command;

use touchline_viz::{ViewKind, ViewSpec};

/// The share of a view's pixels that must differ from the empty recording's: images fill
/// their view once decoded, so 5 % (the viewer's loading dots alone are about 0.5 %).
fn needed(view: &ViewSpec) -> f64 {
    if view.kind == ViewKind::Spatial2D { 0.05 } else { 0.0025 }
}

/// Opens `rrd` (whose data entities are `entities`, its views `views`) in the pinned Rerun's
/// web viewer in headless Chromium with SwiftShader, and fails unless every view's rectangle
/// draws something: at least 0.25 % of its pixels differ from the same blueprint without data
/// (`rerun rrd filter --drop-entity` of every entity), coloured pixels for plots (lines are in
/// the systems' colours, axes and labels grey). Screenshots go to `CARGO_TARGET_TMPDIR` as
/// `<name>.png` and `<name>-empty.png`.
pub async fn assert_every_view_draws(
    python: &str,
    (driver, chromium): (&Path, &Path),
    rrd: &Path,
    entities: &[String],
    views: &[ViewSpec],
    name: &str,
) {
    // The same blueprint without data, by Rerun's own filter: what each view looks like
    // when it matches nothing (as the views with leading-`**` filters did).
    let empty = rrd.with_extension("empty.rrd");
    let mut filter = Command::new(python);
    filter.args(["-m", "rerun_cli", "rrd", "filter", "-o"]).arg(&empty);
    for entity in entities
        .iter()
        .map(|e| format!("/{e}"))
        .chain(["/__properties".to_owned()])
    {
        filter.arg("--drop-entity").arg(entity);
    }
    let out = filter.arg(rrd).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let browser = Browser::start(driver, chromium, &VIEWER_ARGS).await;
    // The empty recording first, once its blueprint is in effect: the side panels
    // collapsed, so the first view (trajectories, 3D) shows its green-grey background
    // where the viewer's own sources panel would be white.
    let first = views[0].area;
    let blank = {
        let viewer = WebViewer::serve(python, &empty);
        browser.go(&viewer.url).await;
        browser
            .settled_screenshot(std::time::Duration::from_secs(480), |shot| {
                let [r, g, b] = mean_rgb(shot, drawing_rect(first, shot.width(), shot.height()));
                g > b + 10.0 && g > r
            })
            .await
    };
    // Then the recording, until every view draws (it loads for a while) or the time is up.
    let viewer = WebViewer::serve(python, rrd);
    browser.go(&viewer.url).await;
    let start = std::time::Instant::now();
    let (shot, shares) = loop {
        tokio::time::sleep(std::time::Duration::from_secs(5)).await;
        let Some(shot) = browser.screenshot().await else {
            continue;
        };
        let shares: Vec<f64> = views
            .iter()
            .map(|spec| {
                let plot = matches!(spec.kind, ViewKind::TimeSeries | ViewKind::BarChart);
                drawn_share(
                    &shot,
                    &blank,
                    drawing_rect(spec.area, shot.width(), shot.height()),
                    plot,
                )
            })
            .collect();
        if views.iter().zip(&shares).all(|(v, s)| *s >= needed(v))
            || start.elapsed() > std::time::Duration::from_secs(480)
        {
            break (shot, shares);
        }
    };
    drop(viewer);
    browser.stop().await;
    let kept = Path::new(env!("CARGO_TARGET_TMPDIR"));
    shot.save(kept.join(format!("{name}.png"))).unwrap();
    blank.save(kept.join(format!("{name}-empty.png"))).unwrap();
    eprintln!(
        "recording screenshot: {} after {:?}",
        kept.join(format!("{name}.png")).display(),
        start.elapsed()
    );
    let mut empty_views = Vec::new();
    for (spec, share) in views.iter().zip(&shares) {
        eprintln!("{:>6.2} % drawn: {}", share * 100.0, spec.name);
        if *share < needed(spec) {
            empty_views.push(format!("{} ({:.2} %)", spec.name, share * 100.0));
        }
    }
    assert!(
        empty_views.is_empty(),
        "views that draw nothing in {}: {empty_views:?}",
        rrd.display()
    );
}

/// The `rerun` binary of the rerun-sdk of `python`. A server is started as that binary, not
/// as `python -m rerun_cli` (which runs it as a child): killing the wrapper left the server
/// running, drawing CPU from every later test.
pub fn rerun_binary(python: &str) -> PathBuf {
    let out = Command::new(python)
        .args([
            "-c",
            "import os, rerun_cli; print(os.path.join(os.path.dirname(rerun_cli.__file__), 'rerun'))",
        ])
        .output()
        .unwrap();
    PathBuf::from(String::from_utf8_lossy(&out.stdout).trim())
}

/// chromedriver and a Chromium it can drive, or a notice and `None` (CI must have them).
pub fn chromedriver(test: &str) -> Option<(PathBuf, PathBuf)> {
    let find = |var: &str, names: &[&str]| {
        std::env::var_os(var).map(PathBuf::from).or_else(|| {
            names
                .iter()
                .flat_map(|n| ["/usr/bin", "/usr/local/bin", "/usr/lib/chromium"].map(|d| Path::new(d).join(n)))
                .find(|p| p.is_file())
        })
    };
    let driver = find("TOUCHLINE_CHROMEDRIVER", &["chromedriver"]);
    let browser = find("TOUCHLINE_CHROMIUM", &["chromium", "chromium-browser", "google-chrome"]);
    if let (Some(d), Some(b)) = (&driver, &browser) {
        return Some((d.clone(), b.clone()));
    }
    assert!(
        !super::optional_tools_required(),
        "no chromedriver/chromium (found {driver:?}, {browser:?}); CI installs them: see .ci/run"
    );
    eprintln!(
        "NOTICE: {test} SKIPPED: no chromedriver and chromium; enable it with `apt-get install chromium chromium-driver` \
         or TOUCHLINE_CHROMEDRIVER / TOUCHLINE_CHROMIUM"
    );
    None
}

/// Chromium for the dashboard's pages: no GPU, a tall window.
pub const PAGE_ARGS: [&str; 5] = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--window-size=1400,2600",
];

/// Chromium for Rerun's web viewer: WebGPU/WebGL drawn by SwiftShader, the software
/// rasteriser, as on a machine without a GPU; a laptop-sized window.
pub const VIEWER_ARGS: [&str; 6] = [
    "--headless=new",
    "--no-sandbox",
    "--disable-dev-shm-usage",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--window-size=1280,800",
];

/// A W3C WebDriver session over plain HTTP.
pub struct Browser {
    http: reqwest::Client,
    session: String,
    driver: std::process::Child,
}

impl Browser {
    pub async fn start(driver: &Path, chromium: &Path, args: &[&str]) -> Browser {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        // Its output is not the test's: an inherited stdout would outlive a failed test.
        let child = Command::new(driver)
            .arg(format!("--port={port}"))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let base = format!("http://127.0.0.1:{port}");
        let http = reqwest::Client::new();
        let capabilities = serde_json::json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {"binary": chromium, "args": args},
        }}});
        let mut session = None;
        for _ in 0..100 {
            if let Ok(r) = http.post(format!("{base}/session")).json(&capabilities).send().await {
                let body: serde_json::Value = r.json().await.unwrap();
                session = Some(
                    body["value"]["sessionId"]
                        .as_str()
                        .unwrap_or_else(|| panic!("{body}"))
                        .to_owned(),
                );
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
        Browser {
            http,
            session: format!("{base}/session/{}", session.expect("chromedriver did not answer")),
            driver: child,
        }
    }

    pub async fn call(&self, method: reqwest::Method, path: &str, body: serde_json::Value) -> serde_json::Value {
        let mut request = self.http.request(method, format!("{}{path}", self.session));
        if !body.is_null() {
            request = request.json(&body);
        }
        let r = request.send().await.unwrap();
        let body: serde_json::Value = r.json().await.unwrap();
        assert!(body["value"].get("error").is_none(), "webdriver {path}: {body}");
        body["value"].clone()
    }

    pub async fn go(&self, url: &str) {
        self.call(reqwest::Method::POST, "/url", serde_json::json!({ "url": url }))
            .await;
    }

    pub async fn script(&self, script: &str) -> serde_json::Value {
        self.call(
            reqwest::Method::POST,
            "/execute/sync",
            serde_json::json!({ "script": script, "args": [] }),
        )
        .await
    }

    pub async fn stop(self) {
        let _ = self.http.delete(&self.session).send().await;
    }

    /// A screenshot, or `None` where the renderer was too busy to take one (the WebDriver
    /// call times out while a software rasteriser draws a heavy frame).
    pub async fn screenshot(&self) -> Option<image::RgbaImage> {
        use base64::Engine as _;
        let r = self
            .http
            .get(format!("{}/screenshot", self.session))
            .send()
            .await
            .unwrap();
        let body: serde_json::Value = r.json().await.ok()?;
        let png = base64::engine::general_purpose::STANDARD
            .decode(body["value"].as_str()?)
            .unwrap();
        Some(
            image::load_from_memory_with_format(&png, image::ImageFormat::Png)
                .unwrap()
                .to_rgba8(),
        )
    }

    /// A screenshot once the page has stopped changing and `ready` holds: two in a row, 5 s
    /// apart, alike (the viewer draws with a software rasteriser and takes its time; a page
    /// that has not yet had its data can hold still too, hence `ready`).
    pub async fn settled_screenshot(
        &self,
        within: std::time::Duration,
        ready: impl Fn(&image::RgbaImage) -> bool,
    ) -> image::RgbaImage {
        let start = std::time::Instant::now();
        let mut last: Option<image::RgbaImage> = None;
        loop {
            tokio::time::sleep(std::time::Duration::from_secs(5)).await;
            if let Some(next) = self.screenshot().await {
                if last.as_ref().is_some_and(|l| *l == next) && ready(&next) {
                    return next;
                }
                last = Some(next);
            }
            assert!(start.elapsed() < within, "the page did not settle within {within:?}");
        }
    }
}

impl Drop for Browser {
    /// The driver (and its browser) go with the test, passed or failed.
    fn drop(&mut self) {
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

/// `rerun --serve-web FILE` of the pinned rerun-sdk on free ports: the web viewer's address
/// that opens the file, and the server (killed when dropped).
pub struct WebViewer {
    pub url: String,
    child: std::process::Child,
}

impl WebViewer {
    pub fn serve(python: &str, rrd: &Path) -> WebViewer {
        let free = || {
            std::net::TcpListener::bind("127.0.0.1:0")
                .unwrap()
                .local_addr()
                .unwrap()
                .port()
        };
        let (web, grpc) = (free(), free());
        let child = Command::new(rerun_binary(python))
            .args(["--serve-web", "--hide-welcome-screen"])
            .arg(format!("--web-viewer-port={web}"))
            .arg(format!("--port={grpc}"))
            .arg(rrd)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        for _ in 0..300 {
            if std::net::TcpStream::connect(("127.0.0.1", web)).is_ok()
                && std::net::TcpStream::connect(("127.0.0.1", grpc)).is_ok()
            {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        WebViewer {
            // WebGL rather than WebGPU: with the software rasteriser it draws a loading recording
            // about twice as fast (60 against 140 s until the page settles, measured here).
            url: format!("http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy&renderer=webgl"),
            child,
        }
    }
}

impl Drop for WebViewer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The part of a view's area that holds its drawing: inside the viewport (below the viewer's
/// top bar and above its collapsed time panel), below the view's title bar, away from the
/// borders between views.
fn drawing_rect(area: touchline_viz::ViewArea, width: u32, height: u32) -> (u32, u32, u32, u32) {
    const TOP_BAR: f32 = 30.0;
    const TIME_PANEL: f32 = 34.0;
    const TITLE: f32 = 26.0;
    let (w, h) = (width as f32, height as f32 - TOP_BAR - TIME_PANEL);
    let (x0, x1) = (area.x0 * w, area.x1 * w);
    let (y0, y1) = (TOP_BAR + area.y0 * h + TITLE, TOP_BAR + area.y1 * h);
    let (mx, my) = ((x1 - x0) * 0.08, (y1 - y0) * 0.08);
    ((x0 + mx) as u32, (y0 + my) as u32, (x1 - mx) as u32, (y1 - my) as u32)
}

/// The mean colour of `rect` in `shot`.
fn mean_rgb(shot: &image::RgbaImage, (x0, y0, x1, y1): (u32, u32, u32, u32)) -> [f64; 3] {
    let mut sum = [0.0f64; 3];
    let mut n = 0.0;
    for y in y0..y1.min(shot.height()) {
        for x in x0..x1.min(shot.width()) {
            let p = shot.get_pixel(x, y).0;
            for (s, v) in sum.iter_mut().zip(p) {
                *s += f64::from(v);
            }
            n += 1.0;
        }
    }
    sum.map(|s| s / f64::max(n, 1.0))
}

/// The share of the pixels of `rect` in which `shot` differs from `empty` (any channel by
/// more than 40 of 255); with `coloured`, only pixels of a colour (not grey: a plot's lines
/// are in the systems' colours, its axes, grid and labels grey in both screenshots, and a
/// changed axis range alone is no data drawn).
fn drawn_share(
    shot: &image::RgbaImage,
    empty: &image::RgbaImage,
    (x0, y0, x1, y1): (u32, u32, u32, u32),
    coloured: bool,
) -> f64 {
    let mut drawn = 0usize;
    let mut all = 0usize;
    for y in y0..y1.min(shot.height()).min(empty.height()) {
        for x in x0..x1.min(shot.width()).min(empty.width()) {
            let (a, b) = (shot.get_pixel(x, y).0, empty.get_pixel(x, y).0);
            all += 1;
            let differs = a.iter().zip(b).take(3).any(|(p, q)| p.abs_diff(q) > 40);
            let rgb = &a[..3];
            let chroma = rgb.iter().max().unwrap() - rgb.iter().min().unwrap();
            if differs && (!coloured || chroma > 50) {
                drawn += 1;
            }
        }
    }
    drawn as f64 / all.max(1) as f64
}
