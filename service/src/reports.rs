//! Run reports over HTTP (issue 7): `GET /api/runs/{id}/report/{file}` serves a file of the
//! run's report folder (`report/` inside the run's folder), writing the report first when it
//! is missing, exactly as `allphotons runs report ID` does with its default flags: the run
//! exported as a measurement folder (`histogram.npy`, `scene.toml`) and reconstructed
//! (`result.json`, `curve.png` with the pixel-summed time curve and the model fit,
//! `convergence.png` with mu_s' per round, `comparison.png`, `target.png`, and each chart as
//! SVG too: `curve.svg`, `convergence.svg`, `comparison.svg`, `target.svg`).
//!
//! The report is built on `spawn_blocking` in a temporary folder beside the run and renamed
//! into place, so a reader never sees half a report and two requests at once cost two builds
//! but leave one report. A run still being written is refused with 409.

use std::path::Path;

use axum::extract::{Path as UrlPath, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

use super::api::AppState;
use super::error::ApiError;
use allphotons_engine::report::{default_report, write_report, REPORT_DIR};
use allphotons_runstore::{RunState, RunStore};

/// The files a report folder serves, with their content types.
/// Only these names are served (an exact match): a path, `..`, an encoded slash or any other
/// file of the folder is a 404.
pub const FILES: [(&str, &str); 11] = [
    ("result.json", "application/json"),
    ("curve.png", "image/png"),
    ("convergence.png", "image/png"),
    ("comparison.png", "image/png"),
    ("target.png", "image/png"),
    ("curve.svg", "image/svg+xml"),
    ("convergence.svg", "image/svg+xml"),
    ("comparison.svg", "image/svg+xml"),
    ("target.svg", "image/svg+xml"),
    ("histogram.npy", "application/octet-stream"),
    ("scene.toml", "text/plain; charset=utf-8"),
];

/// `/api/runs/{id}/report/{file}`.
pub fn routes() -> Router<AppState> {
    Router::new().route("/api/runs/{id}/report/{file}", get(report_file))
}

async fn report_file(
    State(state): State<AppState>,
    UrlPath((id, file)): UrlPath<(String, String)>,
) -> Result<Response, ApiError> {
    let Some(&(name, content_type)) = FILES.iter().find(|(n, _)| *n == file) else {
        return Err(ApiError::not_found(format!(
            "a run report has no file {file:?}; it has {}",
            FILES.map(|(n, _)| n).join(", ")
        )));
    };
    let store = state.store.clone();
    let bytes = tokio::task::spawn_blocking(move || read_or_build(&store, &id, name))
        .await
        .map_err(|e| ApiError::internal(format!("building the report: {e}")))??;
    Ok((
        [(header::CONTENT_TYPE, HeaderValue::from_static(content_type))],
        bytes,
    )
        .into_response())
}

fn read_or_build(store: &RunStore, id: &str, name: &str) -> Result<Vec<u8>, ApiError> {
    let manifest = store.show(id).map_err(|e| ApiError::from_store(&e))?;
    if manifest.state == RunState::Running {
        return Err(ApiError::conflict(format!(
            "run {id} is still being written; its report can be made once it has ended"
        )));
    }
    let run_dir = store.root().join(&manifest.run_id);
    let dir = run_dir.join(REPORT_DIR);
    if !dir.join("result.json").is_file() {
        build(&run_dir, id, store)?;
    }
    std::fs::read(dir.join(name)).map_err(|e| {
        ApiError::internal(format!(
            "cannot read {}: {e}; delete the report folder to rebuild it",
            dir.join(name).display()
        ))
    })
}

fn build(run_dir: &Path, id: &str, store: &RunStore) -> Result<(), ApiError> {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let tmp = run_dir.join(format!(".{REPORT_DIR}.tmp-{}-{nanos}", std::process::id()));
    let (model, settings) = default_report();
    let built = write_report(store, id, &tmp, &model, &settings);
    if let Err(e) = built {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            format!("cannot make the report of run {id}: {e:#}"),
        ));
    }
    tracing::info!(message = "Run report written.", run_id = %id);
    if std::fs::rename(&tmp, run_dir.join(REPORT_DIR)).is_err() {
        // Another request finished first; its report stands.
        let _ = std::fs::remove_dir_all(&tmp);
    }
    Ok(())
}
