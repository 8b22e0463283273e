//! The OpenAPI document: every operation as its handler declares it, plus what no
//! handler names (added here in one place so the document tells the whole truth): who
//! may call it (the security schemes, each operation's requirement and role, from
//! `routes.rs`), the refusals of authentication, 503 when a store is out of reach, 408
//! past the request deadline, the body refusals of a JSON body, and 422 for bad
//! parameters.

use std::collections::HashMap;

use axum::http::Method;
use utoipa::OpenApi;
use utoipa::openapi::path::Operation;
use utoipa::openapi::security::{
    ApiKey, ApiKeyValue, Http, HttpAuthScheme, SecurityRequirement, SecurityScheme,
};
use utoipa::openapi::{Content, Ref, RefOr, Response};

use crate::access::{Access, SESSION_COOKIE};

#[derive(OpenApi)]
#[openapi(
    info(
        title = "squatwatch",
        description = "Rail surface defect detection from SMW axle box accelerations, and the WERAN wheel/rail model."
    ),
    paths(
        crate::livez,
        crate::readyz,
        crate::sessions::log_in,
        crate::sessions::who_am_i,
        crate::sessions::log_out,
        crate::tokens::list_tokens,
        crate::tokens::create_token,
        crate::tokens::revoke_token,
        crate::audit::list_events,
        crate::simulations::create_simulation,
        crate::simulations::get_simulation,
        crate::simulations::get_series,
        crate::simulations::get_spectrum,
        crate::simulations::get_tile,
        crate::simulations::get_trace,
        crate::studies::create_study,
        crate::studies::get_study,
        crate::studies::cancel_study,
        crate::studies::get_table,
        crate::studies::get_plots,
        crate::track_fits::create_fit,
        crate::track_fits::get_fit,
        crate::jobs::get_job,
        crate::jobs::cancel_job,
        crate::tus::options,
        crate::tus::create,
        crate::tus::head,
        crate::tus::patch,
        crate::tus::delete,
        crate::bundles::create_bundle,
        crate::bundles::get_bundle,
        crate::bundles::seal_bundle,
        crate::trips::list_trips,
        crate::tiles::get_trip,
        crate::tiles::tile,
        crate::tiles::trace,
        crate::detections::trip_detections,
        crate::detections::process_trip,
        crate::models::create_model,
        crate::models::list_models,
        crate::models::get_model,
        crate::models::get_artefact,
        crate::models::activate_model,
        crate::sites::line_sites,
        crate::sites::get_site,
        crate::sites::put_verdict
    ),
    components(schemas(
        crate::Problem,
        crate::ProblemItem,
        crate::sessions::LoginRequest,
        crate::sessions::SessionView,
        crate::tokens::TokenView,
        crate::tokens::TokenList,
        crate::tokens::NewTokenRequest,
        crate::tokens::CreatedToken,
        crate::audit::AuditEvent,
        crate::audit::AuditPage,
        crate::simulations::SimulationView,
        crate::simulations::SimulationLinks,
        crate::simulations::SimulationRecordingView,
        crate::studies::StudyView,
        crate::studies::StudyLinks,
        crate::studies::CancelledStudy,
        crate::track_fits::TrackFitView,
        crate::jobs::JobView,
        crate::jobs::CancelView,
        crate::bundles::NewBundle,
        crate::bundles::UploadId,
        crate::bundles::Sha256Hex,
        crate::bundles::SealBundle,
        crate::bundles::BundleView,
        crate::trips::TripList,
        crate::trips::TripListItem,
        crate::tiles::TripView,
        crate::tiles::TileGeometry,
        crate::tiles::TraceView,
        crate::tiles::FixView,
        crate::detections::DetectionView,
        crate::detections::ProcessingView,
        crate::detections::TripDetections,
        crate::detections::ProcessRequest,
        crate::detections::ProcessQueued,
        crate::models::NewModelRequest,
        crate::models::ModelView,
        crate::models::ModelList,
        crate::models::ActivationView,
        crate::sites::SiteView,
        crate::sites::SiteMap,
        crate::sites::SiteDetail,
        crate::sites::PassView,
        crate::sites::VerdictRequest
    ))
)]
struct ApiDoc;

/// The OpenAPI document of the API.
pub fn openapi() -> utoipa::openapi::OpenApi {
    let mut doc = ApiDoc::openapi();
    if let Some(c) = doc.components.as_mut() {
        c.add_security_scheme(
            "bearer",
            SecurityScheme::Http(
                Http::builder()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some("An API token: `Authorization: Bearer swt_…`"))
                    .build(),
            ),
        );
        c.add_security_scheme(
            "session",
            SecurityScheme::ApiKey(ApiKey::Cookie(ApiKeyValue::with_description(
                SESSION_COOKIE,
                "A browser session (POST /api/v1/session); its state-changing requests also \
                 send the sw_csrf cookie's value in X-CSRF-Token",
            ))),
        );
    }
    let access: HashMap<(Method, &str), Access> = crate::routes::operations()
        .into_iter()
        .map(|o| ((o.method, o.path), o.access))
        .collect();
    for (path, item) in &mut doc.paths.paths {
        let ops = [
            ("GET", &mut item.get),
            ("PUT", &mut item.put),
            ("POST", &mut item.post),
            ("DELETE", &mut item.delete),
            ("OPTIONS", &mut item.options),
            ("HEAD", &mut item.head),
            ("PATCH", &mut item.patch),
        ];
        for (method, op) in ops {
            if let Some(op) = op {
                let m = Method::from_bytes(method.as_bytes()).unwrap_or(Method::GET);
                if let Some(a) = access.get(&(m, routed_path(path).as_str())) {
                    add_access(*a, op);
                }
                add_common_answers(path, method, op);
            }
        }
    }
    doc
}

fn problem(description: &str) -> RefOr<Response> {
    let mut r = Response::new(description);
    r.content.insert(
        "application/problem+json".into(),
        RefOr::T(Content::new(Some(
            RefOr::<utoipa::openapi::schema::Schema>::Ref(Ref::from_schema_name("Problem")),
        ))),
    );
    RefOr::T(r)
}

/// The route template of a documented path. A tile's documented path names its
/// extension (`{x}.png`), which a route template cannot: the route is `{x}` and the
/// handler takes the `.png` off.
pub(crate) fn routed_path(documented: &str) -> String {
    documented.replace("{x}.png", "{x}")
}

/// Who may call the operation: its security requirement, its role in the
/// description, and the refusals of authentication.
fn add_access(access: Access, op: &mut Operation) {
    let role = match access {
        Access::Open => {
            op.security = Some(vec![]);
            return;
        }
        Access::Metrics => {
            return;
        }
        Access::Role(r) => r,
    };
    let none: [&str; 0] = [];
    op.security = Some(vec![
        SecurityRequirement::new("bearer", none),
        SecurityRequirement::new("session", none),
    ]);
    let note = format!(
        "Role: `{}` or above (viewer < uploader < engineer < admin).",
        role.as_str()
    );
    op.description = Some(match op.description.take() {
        Some(d) if !d.is_empty() => format!("{d}\n\n{note}"),
        _ => note,
    });
    let mut add = |status: &str, description: &str| {
        op.responses
            .responses
            .entry(status.into())
            .or_insert_with(|| problem(description));
    };
    add(
        "401",
        "no credentials, or a token or session that is unknown, revoked or expired",
    );
    add(
        "403",
        "the caller's role is below the operation's, or a session's request lacks its CSRF token",
    );
    add(
        "429",
        "too many failed authentications from this address; Retry-After says when to try again",
    );
}

fn add_common_answers(path: &str, method: &str, op: &mut Operation) {
    let api = path.starts_with("/api/v1/");
    let streams_body = method == "PATCH" && path == "/api/v1/uploads/{id}";
    let json_body = op
        .request_body
        .as_ref()
        .is_some_and(|b| matches!(b, RefOr::T(b) if b.content.contains_key("application/json")));
    let has_params = op.parameters.as_ref().is_some_and(|p| !p.is_empty());
    let mut add = |status: &str, description: &str| {
        op.responses
            .responses
            .entry(status.into())
            .or_insert_with(|| problem(description));
    };
    if api || path == "/readyz" {
        add(
            "503",
            "a store behind the server is out of reach; Retry-After says when to try again",
        );
    }
    if api && !streams_body {
        add(
            "408",
            "the request took longer than the deadline, or its body paused too long",
        );
    }
    if json_body {
        add("400", "the body is not JSON");
        add("413", "the body is larger than 2 MiB");
        add("415", "Content-Type is not application/json");
    }
    if has_params || json_body {
        add(
            "422",
            "a parameter or the body is invalid; `errors` names each",
        );
    }
}
