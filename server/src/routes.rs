//! Every route of the API and who may call it: the one place both are declared. The
//! router is built from [`operations`], so no route exists without its [`Access`];
//! the OpenAPI document states each one's (`openapi.rs`), and `tests/access.rs` calls
//! every one without credentials, with the role below its own, and with its own.

use axum::handler::Handler;
use axum::http::Method;
use axum::routing::{MethodFilter, MethodRouter};
use db::tokens::Role::{Admin, Engineer, Uploader, Viewer};

use crate::access::Access::{self, Metrics, Open, Role};
use crate::{AppState, audit, bundles, detections, jobs, metrics, models, sessions, simulations};
use crate::{sites, studies, track_fits};
use crate::{tiles, tokens, trips, tus};

/// One method on one route template.
pub(crate) struct Operation {
    pub method: Method,
    pub path: &'static str,
    pub access: Access,
    pub route: MethodRouter<AppState>,
}

impl Operation {
    /// Under the request deadline (`request_deadline.rs`): every API operation but
    /// an upload's PATCH, whose body may stream for hours (bounded by its idle time
    /// and minimum rate instead); the health routes answer on their own timeouts.
    pub fn has_deadline(&self) -> bool {
        self.path.starts_with("/api/v1/") && self.method != Method::PATCH
    }
}

fn op<H, T>(method: Method, path: &'static str, access: Access, handler: H) -> Operation
where
    H: Handler<T, AppState>,
    T: 'static,
{
    let filter = MethodFilter::try_from(method.clone()).expect("a standard method");
    Operation {
        method,
        path,
        access,
        route: axum::routing::on(filter, handler),
    }
}

/// Every operation. Uploads and bundles are further limited to their owner for an
/// uploader ([`crate::access::Caller::may_touch`]).
pub(crate) fn operations() -> Vec<Operation> {
    use Method as M;
    vec![
        op(M::GET, "/livez", Open, crate::livez),
        op(M::GET, "/readyz", Open, crate::readyz),
        op(M::GET, "/metrics", Metrics, metrics::render),
        // Browser sessions.
        op(M::POST, sessions::LOGIN_ROUTE, Open, sessions::log_in),
        op(
            M::GET,
            sessions::LOGIN_ROUTE,
            Role(Viewer),
            sessions::who_am_i,
        ),
        op(
            M::DELETE,
            sessions::LOGIN_ROUTE,
            Role(Viewer),
            sessions::log_out,
        ),
        // Jobs.
        op(M::GET, "/api/v1/jobs/{id}", Role(Viewer), jobs::get_job),
        op(
            M::POST,
            "/api/v1/jobs/{id}/cancel",
            Role(Engineer),
            jobs::cancel_job,
        ),
        // Uploads (tus) and bundles: an uploader's own.
        op(M::OPTIONS, "/api/v1/uploads", Open, tus::options),
        op(M::POST, "/api/v1/uploads", Role(Uploader), tus::create),
        op(M::HEAD, "/api/v1/uploads/{id}", Role(Uploader), tus::head),
        op(M::PATCH, "/api/v1/uploads/{id}", Role(Uploader), tus::patch),
        op(
            M::DELETE,
            "/api/v1/uploads/{id}",
            Role(Uploader),
            tus::delete,
        ),
        op(
            M::POST,
            "/api/v1/bundles",
            Role(Uploader),
            bundles::create_bundle,
        ),
        op(
            M::GET,
            "/api/v1/bundles/{id}",
            Role(Uploader),
            bundles::get_bundle,
        ),
        op(
            M::POST,
            "/api/v1/bundles/{id}/seal",
            Role(Uploader),
            bundles::seal_bundle,
        ),
        // Trips and what was found in them.
        op(M::GET, "/api/v1/trips", Role(Viewer), trips::list_trips),
        op(
            M::GET,
            "/api/v1/trips/{trip}",
            Role(Viewer),
            tiles::get_trip,
        ),
        op(
            M::GET,
            "/api/v1/trips/{trip}/channels/{ch}/tiles/{z}/{x}",
            Role(Viewer),
            tiles::tile,
        ),
        op(
            M::GET,
            "/api/v1/trips/{trip}/channels/{ch}/trace",
            Role(Viewer),
            tiles::trace,
        ),
        op(
            M::GET,
            "/api/v1/trips/{trip}/detections",
            Role(Viewer),
            detections::trip_detections,
        ),
        op(
            M::POST,
            "/api/v1/trips/{trip}/process",
            Role(Engineer),
            detections::process_trip,
        ),
        // Detector models.
        op(M::GET, "/api/v1/models", Role(Viewer), models::list_models),
        op(
            M::POST,
            "/api/v1/models",
            Role(Engineer),
            models::create_model,
        ),
        op(
            M::GET,
            "/api/v1/models/{id}",
            Role(Viewer),
            models::get_model,
        ),
        op(
            M::GET,
            "/api/v1/models/{id}/artefact",
            Role(Engineer),
            models::get_artefact,
        ),
        op(
            M::POST,
            "/api/v1/models/{id}/activate",
            Role(Engineer),
            models::activate_model,
        ),
        // The squat map and the defect registry.
        op(
            M::GET,
            "/api/v1/lines/{line}/sites",
            Role(Viewer),
            sites::line_sites,
        ),
        op(M::GET, "/api/v1/sites/{id}", Role(Viewer), sites::get_site),
        op(
            M::PUT,
            "/api/v1/sites/{id}/verdict",
            Role(Engineer),
            sites::put_verdict,
        ),
        // WERAN simulations.
        op(
            M::POST,
            "/api/v1/simulations",
            Role(Engineer),
            simulations::create_simulation,
        ),
        op(
            M::GET,
            "/api/v1/simulations/{id}",
            Role(Viewer),
            simulations::get_simulation,
        ),
        op(
            M::GET,
            "/api/v1/simulations/{id}/series",
            Role(Viewer),
            simulations::get_series,
        ),
        op(
            M::GET,
            "/api/v1/simulations/{id}/spectrum",
            Role(Viewer),
            simulations::get_spectrum,
        ),
        op(
            M::GET,
            "/api/v1/simulations/{id}/tiles/{z}/{x}",
            Role(Viewer),
            simulations::get_tile,
        ),
        op(
            M::GET,
            "/api/v1/simulations/{id}/trace",
            Role(Viewer),
            simulations::get_trace,
        ),
        // Parameter studies.
        op(
            M::POST,
            "/api/v1/studies",
            Role(Engineer),
            studies::create_study,
        ),
        op(
            M::GET,
            "/api/v1/studies/{id}",
            Role(Viewer),
            studies::get_study,
        ),
        op(
            M::POST,
            "/api/v1/studies/{id}/cancel",
            Role(Engineer),
            studies::cancel_study,
        ),
        op(
            M::GET,
            "/api/v1/studies/{id}/table",
            Role(Viewer),
            studies::get_table,
        ),
        op(
            M::GET,
            "/api/v1/studies/{id}/plots",
            Role(Viewer),
            studies::get_plots,
        ),
        // Track fitting.
        op(
            M::POST,
            "/api/v1/tracks/fits",
            Role(Engineer),
            track_fits::create_fit,
        ),
        op(
            M::GET,
            "/api/v1/tracks/fits/{id}",
            Role(Viewer),
            track_fits::get_fit,
        ),
        // Administration.
        op(M::GET, "/api/v1/tokens", Role(Admin), tokens::list_tokens),
        op(M::POST, "/api/v1/tokens", Role(Admin), tokens::create_token),
        op(
            M::DELETE,
            "/api/v1/tokens/{id}",
            Role(Admin),
            tokens::revoke_token,
        ),
        op(M::GET, "/api/v1/audit", Role(Admin), audit::list_events),
    ]
}
