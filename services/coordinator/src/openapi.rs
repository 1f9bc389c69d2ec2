//! The OpenAPI document of `/v1`, generated from the handlers and the body types.

use utoipa::OpenApi;

use crate::model::*;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "la3d coordinator",
        description = "Jobs, progress and labels of la3d datasets."
    ),
    paths(
        crate::api::healthz,
        crate::api::readyz,
        crate::metrics::metrics,
        crate::api::submit,
        crate::api::list_datasets,
        crate::api::dataset,
        crate::api::failures,
        crate::api::skipped,
        crate::api::unlabelled,
        crate::api::retry_failed,
        crate::api::cancel,
        crate::api::resume,
        crate::export::export,
        crate::api::throughput,
        crate::api::worst,
        crate::pictures::overlay,
        crate::api::workers,
        crate::api::claim,
        crate::api::heartbeat,
        crate::api::complete,
        crate::api::fail,
    ),
    components(schemas(
        SubmitDataset,
        Submitted,
        Progress,
        Percentiles,
        DatasetList,
        Failures,
        FailureGroup,
        FailedJobView,
        AttemptView,
        Changed,
        ClaimBody,
        Claimed,
        LeasedJob,
        HeartbeatBody,
        HeartbeatAnswer,
        CompleteBody,
        FailBody,
        FailAnswer,
        WorkerView,
        WorkerList,
        ErrorBody,
        ErrorDetail
    ))
)]
struct ApiDoc;

pub fn document() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}
