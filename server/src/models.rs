//! `/api/v1/models`: detector models. The states and transitions are `db::models`;
//! this module checks requests and answers HTTP.
//!
//! * `POST /api/v1/models` — train a model from a dataset definition
//!   (`docs/detection.md`, "Datasets"); checked whole before anything is written.
//! * `GET /api/v1/models`, `GET /api/v1/models/{id}` — state, training progress,
//!   provenance and the training report, in one answer.
//! * `GET /api/v1/models/{id}/artefact` — the trained detector (for `squatwatch detect`).
//! * `POST /api/v1/models/{id}/activate` — make it the active model; every trip is
//!   reprocessed with it (activating the active model again reprocesses all trips).

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use chrono::{DateTime, Utc};
use db::models::{self, ModelRecord, NewModel, NotActivated};
use detect::dataset::DatasetDef;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;

use crate::error::positive_id;
use crate::{ApiError, AppState, ProblemItem};

/// `POST /api/v1/models` body.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewModelRequest {
    /// The dataset definition (`format: squatwatch-dataset/1`).
    #[schema(value_type = Object)]
    pub dataset: Value,
    /// Activate the model as soon as it is trained.
    #[serde(default)]
    pub activate_when_ready: bool,
}

/// A model as clients see it (the artefact is `/artefact`).
#[derive(Debug, Serialize, ToSchema)]
pub struct ModelView {
    pub id: i64,
    pub name: String,
    /// training, ready, failed or active.
    pub state: String,
    /// The feature definition's version the model reads.
    pub feature_version: i32,
    pub activate_when_ready: bool,
    pub job_id: Option<i64>,
    /// While training: the job's phase and counts.
    #[schema(value_type = Option<Object>)]
    pub progress: Option<Value>,
    /// Why training failed.
    pub failure: Option<String>,
    /// The dataset definition it was trained from.
    #[schema(value_type = Object)]
    pub dataset: Value,
    /// Trips and campaigns read, patches per class.
    #[schema(value_type = Option<Object>)]
    pub provenance: Option<Value>,
    /// The training report: penalty search, threshold, out-of-fold confusion, false
    /// alarms per channel-km, and `leave_one_defect_out` (each of the trips' measured
    /// defects held out of a refit: its passages and how they were called).
    #[schema(value_type = Option<Object>)]
    pub report: Option<Value>,
    pub created_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
    pub activated_at: Option<DateTime<Utc>>,
}

/// Models, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub struct ModelList {
    pub models: Vec<ModelView>,
}

/// What an activation did.
#[derive(Debug, Serialize, ToSchema)]
pub struct ActivationView {
    pub model: ModelView,
    /// Trips queued for processing with the model.
    pub trips_queued: u64,
}

fn state_name(s: models::ModelState) -> &'static str {
    match s {
        models::ModelState::Training => "training",
        models::ModelState::Ready => "ready",
        models::ModelState::Failed => "failed",
        models::ModelState::Active => "active",
    }
}

fn view(m: ModelRecord) -> ModelView {
    ModelView {
        id: m.id,
        name: m.name,
        state: state_name(m.state).into(),
        feature_version: m.feature_version,
        activate_when_ready: m.activate_when_ready,
        job_id: m.job_id,
        progress: m.progress,
        failure: m.failure,
        dataset: m.dataset,
        provenance: m.provenance,
        report: m.report,
        created_at: m.created_at,
        finished_at: m.finished_at,
        activated_at: m.activated_at,
    }
}

/// Every finding of a dataset definition, including whether its trips exist and
/// carry ground truth.
async fn dataset_issues(state: &AppState, raw: &Value) -> Result<DatasetDef, ApiError> {
    let def: DatasetDef = serde_path_to_error::deserialize(raw).map_err(|e| {
        let at = e.path().to_string();
        ApiError::invalid_at(format!("body.dataset.{at}"), e.into_inner().to_string())
    })?;
    let mut errors: Vec<ProblemItem> = def
        .issues()
        .into_iter()
        .map(|i| ProblemItem {
            location: format!("body.dataset.{}", i.field),
            reason: i.reason,
        })
        .collect();
    // Known defects the trips carry: their defects.csv rows and confirmed sites.
    let mut known_defects = 0;
    for (i, &t) in def.trips.iter().enumerate() {
        if t <= 0 || db::trips::get_trip(&state.pool, t).await?.is_none() {
            errors.push(ProblemItem {
                location: format!("body.dataset.trips[{i}]"),
                reason: format!("trip {t} does not exist"),
            });
            continue;
        }
        known_defects += db::trips::trip_defects(&state.pool, t).await?.len();
        for line in db::sites::lines_of(&state.pool, t, &[]).await? {
            known_defects += db::sites::with_verdicts(&state.pool, &line)
                .await?
                .iter()
                .filter(|s| s.verdict.as_deref() == Some("confirmed"))
                .count();
        }
    }
    known_defects += study_issues(state, &def, &mut errors).await?;
    if errors.is_empty() && def.campaigns.is_empty() && known_defects == 0 {
        errors.push(ProblemItem {
            location: "body.dataset.trips".into(),
            reason: "the named trips carry no known defect (defects.csv rows or confirmed \
                     sites): a model needs defects besides plain track"
                .into(),
        });
    }
    if errors.is_empty() {
        Ok(def)
    } else {
        Err(ApiError::invalid(errors))
    }
}

/// Most findings reported for the cases of one study.
const MAX_CASE_ISSUES: usize = 50;

/// Every finding about the studies `def` names, into `errors`; the number of cases
/// that will be labelled passages. A study must have ended (its table built), and each
/// case that ran must have its ABA stored and enough run around its defects for a
/// patch (`detect::simulated::context_issues`); cases that failed are left out.
async fn study_issues(
    state: &AppState,
    def: &DatasetDef,
    errors: &mut Vec<ProblemItem>,
) -> Result<usize, ApiError> {
    let params = def.channel_params();
    let mut passages = 0;
    for (i, st) in def.studies.iter().enumerate() {
        let at = format!("body.dataset.studies[{i}]");
        let id = st.study_id;
        let Some(study) = db::studies::get(&state.pool, id).await? else {
            errors.push(ProblemItem {
                location: format!("{at}.study_id"),
                reason: format!("study {id} does not exist"),
            });
            continue;
        };
        if study.finished_at.is_none() {
            errors.push(ProblemItem {
                location: format!("{at}.study_id"),
                reason: format!("study {id} has not ended: name it once its table is built"),
            });
            continue;
        }
        let mut found = Vec::new();
        let mut ran = 0;
        for case in db::studies::training_cases(&state.pool, id).await? {
            if !case.done {
                continue;
            }
            ran += 1;
            let k = case.case_index;
            let reason = if case.aba.recording().is_none() {
                Some(format!(
                    "case {k} ran before its ABA was stored as a recording: run the study again"
                ))
            } else {
                match serde_json::from_value::<weran::Scenario>(case.scenario) {
                    Err(e) => Some(format!("case {k}: scenario: {e}")),
                    Ok(sc) => detect::simulated::context_issues(&sc, &params)
                        .into_iter()
                        .next()
                        .map(|issue| format!("case {k}: {issue}")),
                }
            };
            found.extend(reason);
        }
        if ran == 0 {
            errors.push(ProblemItem {
                location: format!("{at}.study_id"),
                reason: format!("no case of study {id} ran to its end"),
            });
        }
        let more = found.len().saturating_sub(MAX_CASE_ISSUES);
        for reason in found.iter().take(MAX_CASE_ISSUES) {
            errors.push(ProblemItem {
                location: format!("{at}.study_id"),
                reason: reason.clone(),
            });
        }
        if more > 0 {
            errors.push(ProblemItem {
                location: format!("{at}.study_id"),
                reason: format!("and {more} more cases"),
            });
        }
        passages += ran;
    }
    Ok(passages)
}

/// Train a model from a dataset definition: 202 with the model in `training`.
#[utoipa::path(post, path = "/api/v1/models", request_body = NewModelRequest,
    responses((status = 202, body = ModelView),
              (status = 422, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn create_model(
    State(state): State<AppState>,
    body: Result<Json<NewModelRequest>, axum::extract::rejection::JsonRejection>,
) -> Result<(StatusCode, Json<ModelView>), ApiError> {
    let Json(req) = body.map_err(|e| ApiError::invalid_at("body", e.body_text()))?;
    let def = dataset_issues(&state, &req.dataset).await?;
    let new = NewModel {
        name: def.name.clone(),
        feature_version: i32::try_from(detect::features::FEATURE_VERSION).unwrap_or(i32::MAX),
        dataset: serde_json::to_value(&def)
            .map_err(|e| ApiError::invalid_at("body", e.to_string()))?,
        activate_when_ready: req.activate_when_ready,
    };
    let mut tx = state.pool.begin().await.map_err(db::DbError::from)?;
    let id = models::create(&mut tx, &new).await?;
    tx.commit().await.map_err(db::DbError::from)?;
    let m = models::get(&state.pool, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("model {id}")))?;
    Ok((StatusCode::ACCEPTED, Json(view(m))))
}

/// Models, newest first.
#[utoipa::path(get, path = "/api/v1/models", responses((status = 200, body = ModelList)))]
pub async fn list_models(State(state): State<AppState>) -> Result<Json<ModelList>, ApiError> {
    let models = models::list(&state.pool).await?;
    Ok(Json(ModelList {
        models: models.into_iter().map(view).collect(),
    }))
}

async fn model_or_404(state: &AppState, raw: &str) -> Result<ModelRecord, ApiError> {
    let id = positive_id(raw, "model")?;
    models::get(&state.pool, id)
        .await?
        .ok_or_else(|| ApiError::not_found(format!("model {id}")))
}

/// A model: state, progress, provenance, report.
#[utoipa::path(get, path = "/api/v1/models/{id}", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18)),
    responses((status = 200, body = ModelView),
              (status = 404, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn get_model(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<ModelView>, ApiError> {
    let m = model_or_404(&state, &raw).await?;
    Ok(Json(view(m)))
}

/// The trained detector (`detect::detector::Detector` as JSON).
#[utoipa::path(get, path = "/api/v1/models/{id}/artefact", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18)),
    responses((status = 200, body = Object),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 409, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn get_artefact(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<Value>, ApiError> {
    let m = model_or_404(&state, &raw).await?;
    models::detector(&state.pool, m.id)
        .await?
        .map(Json)
        .ok_or_else(|| {
            ApiError::Conflict(format!(
                "model {} is {}: no artefact",
                m.id,
                state_name(m.state)
            ))
        })
}

/// Make a trained model the active one; every trip is queued for processing with it.
#[utoipa::path(post, path = "/api/v1/models/{id}/activate", params(("id" = i64, Path, minimum = 1, maximum = 9.0e18)),
    responses((status = 200, body = ActivationView),
              (status = 404, body = crate::Problem, content_type = "application/problem+json"),
              (status = 409, body = crate::Problem, content_type = "application/problem+json")))]
pub async fn activate_model(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<ActivationView>, ApiError> {
    let id = positive_id(&raw, "model")?;
    let mut tx = state.pool.begin().await.map_err(db::DbError::from)?;
    let a = match models::try_activate(&mut tx, id).await? {
        Ok(a) => a,
        Err(NotActivated::Missing) => return Err(ApiError::not_found(format!("model {id}"))),
        Err(NotActivated::NotReady(s)) => {
            return Err(ApiError::Conflict(format!(
                "model {id} is {}: only a trained model (ready or active) can be activated",
                state_name(s)
            )));
        }
    };
    tx.commit().await.map_err(db::DbError::from)?;
    let m = model_or_404(&state, &raw).await?;
    Ok(Json(ActivationView {
        model: view(m),
        trips_queued: a.trips_queued,
    }))
}
