//! A simulation's series and spectrum written from its results blob
//! (`weran::stored`, `ResultsLayout::Columns`) when they are asked for: the CSV is
//! `squatwatch simulate`'s text, the JSON its columns. The blob is read by ranges: a
//! whole series streams a chunk of rows at a time, so neither a 2-million-step run's
//! text nor its blob is ever held whole; a decimation holds one column at a time.

use axum::body::{Body, Bytes};
use axum::response::{IntoResponse, Response};
use futures_util::{StreamExt, stream};
use weran::stored::{self, HEADER_BYTES, Layout, SERIES_CSV_HEADER, SeriesColumn};

use super::{peak_preserving, stored as stored_response};
use crate::ApiError;

/// Rows (CSV) or values (JSON) per chunk of a streamed body: six reads of 64 KiB, and
/// about 1.5 ms of formatting, so one chunk never holds the runtime thread for long.
const CHUNK: usize = 8192;

/// A simulation's results blob, its header checked.
#[derive(Clone)]
pub(super) struct Results {
    blobs: blob::BlobStore,
    key: String,
    layout: Layout,
}

fn damaged(what: &str, e: &dyn std::fmt::Display) -> ApiError {
    ApiError::Db(db::DbError::Invalid(format!("{what}: {e}")))
}

impl Results {
    /// The blob at `key`: its header read and checked against its length.
    pub(super) async fn open(blobs: &blob::BlobStore, key: String) -> Result<Self, ApiError> {
        let len = blobs
            .size(&key)
            .await?
            .ok_or_else(|| damaged(&key, &"missing"))?;
        if len < HEADER_BYTES as u64 {
            return Err(damaged(
                &key,
                &format!("{len} bytes: shorter than its header"),
            ));
        }
        let header = blobs.get_range(&key, 0..HEADER_BYTES as u64).await?;
        let layout = Layout::parse(&header, len).map_err(|e| damaged(&key, &e))?;
        Ok(Self {
            blobs: blobs.clone(),
            key,
            layout,
        })
    }

    /// The `want` f64s of `range` of the blob; a read short of them (a blob changed
    /// under the answer) is an error, never values of gaps.
    async fn values(&self, range: std::ops::Range<u64>, want: usize) -> Result<Vec<f64>, ApiError> {
        if want == 0 {
            return Ok(Vec::new());
        }
        let b = self.blobs.get_range(&self.key, range).await?;
        let values: Vec<f64> = stored::f64s(&b).collect();
        if values.len() != want {
            return Err(damaged(
                &self.key,
                &format!("{} values read of {want}", values.len()),
            ));
        }
        Ok(values)
    }

    /// Samples `rows` of `column`.
    async fn column(
        &self,
        column: SeriesColumn,
        rows: std::ops::Range<usize>,
    ) -> Result<Vec<f64>, ApiError> {
        let want = rows.len();
        self.values(self.layout.series_bytes(column, rows), want)
            .await
    }

    /// Rows `rows` of the series CSV.
    async fn csv_rows(&self, rows: std::ops::Range<usize>) -> std::io::Result<Bytes> {
        let mut columns = Vec::with_capacity(6);
        for c in SeriesColumn::ALL {
            columns.push(self.column(c, rows.clone()).await.map_err(io_error)?);
        }
        let mut buf = Vec::with_capacity(rows.len() * 64);
        // Every column holds rows.len() values (`column` checks).
        (0..rows.len())
            .map(|i| std::array::from_fn(|k| columns[k][i]))
            .try_for_each(|row| stored::write_series_csv_row(&mut buf, row))?;
        Ok(Bytes::from(buf))
    }

    /// The whole series as CSV, streamed.
    pub(super) fn series_csv(self) -> Response {
        let n = self.layout.n_rows;
        let head = stream::once(async { Ok(Bytes::from_static(SERIES_CSV_HEADER.as_bytes())) });
        let rows = stream::iter((0..n).step_by(CHUNK)).then(move |start| {
            let r = self.clone();
            async move { r.csv_rows(start..(start + CHUNK).min(n)).await }
        });
        streamed("text/csv; charset=utf-8", head.chain(rows))
    }

    /// The whole series as JSON columns, streamed:
    /// `{"sample_rate_hz": …, "t_s": […], …, "aba_m_per_s2": […]}`.
    pub(super) fn series_json(self) -> Response {
        let n = self.layout.n_rows;
        let mut head = b"{\"sample_rate_hz\":".to_vec();
        write_json_number(&mut head, self.layout.sample_rate_hz);
        let pieces = SeriesColumn::ALL.into_iter().flat_map(move |c| {
            let values = (0..n)
                .step_by(CHUNK)
                .map(move |s| Piece::Values(c, s..(s + CHUNK).min(n)));
            std::iter::once(Piece::Open(c))
                .chain(values)
                .chain(std::iter::once(Piece::Close))
        });
        let body = stream::once(async move { Ok(Bytes::from(head)) })
            .chain(stream::iter(pieces).then(move |p| {
                let r = self.clone();
                async move { r.piece(p).await }
            }))
            .chain(stream::once(async { Ok(Bytes::from_static(b"}")) }));
        streamed("application/json", body)
    }

    async fn piece(&self, p: Piece) -> std::io::Result<Bytes> {
        Ok(match p {
            Piece::Open(c) => Bytes::from(format!(",\"{}\":[", c.json_name())),
            Piece::Close => Bytes::from_static(b"]"),
            Piece::Values(c, rows) => {
                let first = rows.start == 0;
                let values = self.column(c, rows).await.map_err(io_error)?;
                let mut buf = Vec::with_capacity(values.len() * 24);
                for (k, v) in values.into_iter().enumerate() {
                    if k > 0 || !first {
                        buf.push(b',');
                    }
                    write_json_number(&mut buf, v);
                }
                Bytes::from(buf)
            }
        })
    }

    /// At most `max` samples of every column, the peaks of |ABA| kept: the whole
    /// series, streamed, when it has no more than `max`.
    pub(super) async fn series_json_decimated(self, max: usize) -> Result<Response, ApiError> {
        let all = 0..self.layout.n_rows;
        if all.len() <= max {
            return Ok(self.series_json());
        }
        let aba = self.column(SeriesColumn::Aba, all.clone()).await?;
        let keep = peak_preserving(&aba, max);
        let mut out = serde_json::Map::new();
        out.insert("sample_rate_hz".into(), self.layout.sample_rate_hz.into());
        for c in SeriesColumn::ALL {
            let read;
            let values = if c == SeriesColumn::Aba {
                &aba
            } else {
                read = self.column(c, all.clone()).await?;
                &read
            };
            let kept: Vec<f64> = keep
                .iter()
                .filter_map(|&i| values.get(i).copied())
                .collect();
            out.insert(c.json_name().into(), kept.into());
        }
        Ok(axum::Json(serde_json::Value::Object(out)).into_response())
    }

    /// The spectrum as CSV or JSON columns `{frequency_hz, psd_m2_per_s4_per_hz}`.
    pub(super) async fn spectrum(&self, csv: bool) -> Result<Response, ApiError> {
        let n = self.layout.n_bins;
        let values = self.values(self.layout.spectrum_bytes(), 2 * n).await?;
        let (frequency_hz, psd) = values.split_at(n);
        if csv {
            let mut buf = stored::SPECTRUM_CSV_HEADER.as_bytes().to_vec();
            for (&f, &p) in frequency_hz.iter().zip(psd) {
                stored::write_spectrum_csv_row(&mut buf, f, p)
                    .map_err(|e| damaged(&self.key, &e))?;
            }
            return Ok(stored_response("text/csv; charset=utf-8", buf.into()));
        }
        let body = serde_json::to_vec(&serde_json::json!({
            "frequency_hz": frequency_hz,
            "psd_m2_per_s4_per_hz": psd,
        }))
        .map_err(|e| damaged(&self.key, &e))?;
        Ok(stored_response("application/json", body.into()))
    }
}

/// A part of the streamed series JSON.
enum Piece {
    Open(SeriesColumn),
    Values(SeriesColumn, std::ops::Range<usize>),
    Close,
}

/// A failure in the middle of a streamed body: the transfer stops short.
fn io_error(e: ApiError) -> std::io::Error {
    std::io::Error::other(e.to_string())
}

/// `v` as `serde_json` writes a number (`null` when not finite), appended to `buf`.
fn write_json_number(buf: &mut Vec<u8>, v: f64) {
    // Writing a number into a Vec cannot fail.
    let _ = serde_json::to_writer(&mut *buf, &v);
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
