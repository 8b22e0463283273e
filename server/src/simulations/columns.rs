//! A simulation's series and spectrum written from its results blob
//! (`weran::stored`, `ResultsLayout::Columns`) when they are asked for: the CSV is
//! `squatwatch simulate`'s text, the JSON its columns. Whole series are streamed a
//! chunk of rows at a time, so a 2-million-step run is never held as text.

use axum::body::{Body, Bytes};
use axum::response::{IntoResponse, Response};
use futures_util::{StreamExt, stream};
use weran::stored::{SERIES_CSV_HEADER, SeriesColumn, StoredError, StoredResults};

use super::{peak_preserving, stored};
use crate::ApiError;

/// Rows (CSV) or values (JSON) written per chunk of a streamed body: about 0.5 ms of
/// formatting, so one chunk never holds the runtime thread for long.
const CHUNK: usize = 4096;

/// The results blob of a simulation, checked.
pub(super) struct Results {
    bytes: Bytes,
    what: String,
}

impl Results {
    /// `what` names the blob in the error of a damaged one.
    pub(super) fn check(bytes: Bytes, what: String) -> Result<Self, ApiError> {
        StoredResults::parse(&bytes).map_err(|e| damaged(&what, &e))?;
        Ok(Self { bytes, what })
    }

    /// The blob read in place (checked in [`Results::check`], so this is cheap and
    /// does not fail on the same bytes).
    fn view(&self) -> Result<StoredResults<'_>, StoredError> {
        StoredResults::parse(&self.bytes)
    }

    /// The whole series as CSV, streamed.
    pub(super) fn series_csv(self) -> Result<Response, ApiError> {
        let n = self.view().map_err(|e| damaged(&self.what, &e))?.n_rows();
        let head = stream::once(async { Ok(Bytes::from_static(SERIES_CSV_HEADER.as_bytes())) });
        let rows = stream::iter((0..n).step_by(CHUNK)).map(move |start| {
            let mut buf = Vec::with_capacity(CHUNK * 64);
            self.view()
                .map_err(std::io::Error::other)?
                .write_series_csv_rows(&mut buf, start..(start + CHUNK).min(n))
                .map(|()| Bytes::from(buf))
        });
        Ok(streamed("text/csv; charset=utf-8", head.chain(rows)))
    }

    /// The whole series as JSON columns, streamed:
    /// `{"sample_rate_hz": …, "t_s": […], …, "aba_m_per_s2": […]}`.
    pub(super) fn series_json(self) -> Result<Response, ApiError> {
        let v = self.view().map_err(|e| damaged(&self.what, &e))?;
        let n = v.n_rows();
        let head = format!("{{\"sample_rate_hz\":{}", json_number(v.sample_rate_hz()));
        let pieces = SeriesColumn::ALL.into_iter().flat_map(move |c| {
            let open = std::iter::once(Piece::Open(c));
            let values = (0..n)
                .step_by(CHUNK)
                .map(move |s| Piece::Values(c, s..(s + CHUNK).min(n)));
            open.chain(values).chain(std::iter::once(Piece::Close))
        });
        let body = stream::once(async move { Ok(Bytes::from(head)) })
            .chain(stream::iter(pieces).map(move |p| self.piece(p)))
            .chain(stream::once(async { Ok(Bytes::from_static(b"}")) }));
        Ok(streamed("application/json", body))
    }

    fn piece(&self, p: Piece) -> std::io::Result<Bytes> {
        Ok(match p {
            Piece::Open(c) => Bytes::from(format!(",\"{}\":[", c.json_name())),
            Piece::Close => Bytes::from_static(b"]"),
            Piece::Values(c, rows) => {
                let mut buf = Vec::with_capacity(rows.len() * 24);
                let first = rows.start == 0;
                let view = self.view().map_err(std::io::Error::other)?;
                for (k, v) in view.column(c, rows).enumerate() {
                    if k > 0 || !first {
                        buf.push(b',');
                    }
                    buf.extend_from_slice(json_number(v).as_bytes());
                }
                Bytes::from(buf)
            }
        })
    }

    /// At most `max` samples of every column, the peaks of |ABA| kept.
    pub(super) fn series_json_decimated(&self, max: usize) -> Result<Response, ApiError> {
        let v = self.view().map_err(|e| damaged(&self.what, &e))?;
        let aba: Vec<f64> = v.column(SeriesColumn::Aba, 0..v.n_rows()).collect();
        let keep = peak_preserving(&aba, max);
        let mut out = serde_json::Map::new();
        out.insert("sample_rate_hz".into(), v.sample_rate_hz().into());
        for c in SeriesColumn::ALL {
            let kept: Vec<f64> = keep.iter().map(|&i| v.value(c, i)).collect();
            out.insert(c.json_name().into(), kept.into());
        }
        Ok(axum::Json(serde_json::Value::Object(out)).into_response())
    }

    /// The spectrum as CSV or JSON columns `{frequency_hz, psd_m2_per_s4_per_hz}`.
    pub(super) fn spectrum(&self, csv: bool) -> Result<Response, ApiError> {
        let v = self.view().map_err(|e| damaged(&self.what, &e))?;
        if csv {
            let mut buf = Vec::new();
            v.write_spectrum_csv(&mut buf)
                .map_err(|e| damaged(&self.what, &e))?;
            return Ok(stored("text/csv; charset=utf-8", buf.into()));
        }
        let (frequency_hz, psd): (Vec<f64>, Vec<f64>) = (0..v.n_bins()).map(|k| v.bin(k)).unzip();
        let body = serde_json::to_vec(&serde_json::json!({
            "frequency_hz": frequency_hz,
            "psd_m2_per_s4_per_hz": psd,
        }))
        .map_err(|e| damaged(&self.what, &e))?;
        Ok(stored("application/json", body.into()))
    }
}

/// A part of the streamed series JSON.
enum Piece {
    Open(SeriesColumn),
    Values(SeriesColumn, std::ops::Range<usize>),
    Close,
}

/// `v` as `serde_json` writes a number (`null` when not finite, as before).
fn json_number(v: f64) -> String {
    serde_json::to_string(&v).unwrap_or_else(|_| "null".into())
}

fn damaged(what: &str, e: &dyn std::fmt::Display) -> ApiError {
    ApiError::Db(db::DbError::Invalid(format!("{what}: {e}")))
}

fn streamed(
    content_type: &'static str,
    body: impl futures_util::Stream<Item = std::io::Result<Bytes>> + Send + 'static,
) -> Response {
    let mut r = Body::from_stream(body).into_response();
    r.headers_mut().insert(
        axum::http::header::CONTENT_TYPE,
        axum::http::HeaderValue::from_static(content_type),
    );
    r
}
