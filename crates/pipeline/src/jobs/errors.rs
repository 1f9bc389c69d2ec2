//! How the stages' failures become the contract's records: a stage that could not run is
//! an `ErrorDetail` (transient or not); an object's missing or broken input is its answer.

use la3d_api::ErrorDetail;
use la3d_models::ModelError;

use crate::Failure;

// Why a stage could not run at all (as opposed to an object that got no box) is the
// contract's one error record, `la3d_api::ErrorDetail`: `artifact_error`, `image_error`,
// `model_error` or [`SCENE_OUTPUT_MISSING`], and whether it is worth running again later.

pub(super) fn artifact_error(message: String) -> ErrorDetail {
    ErrorDetail::permanent("artifact_error", message)
}

/// A scene's input file: one that cannot be read now (a store away, a throttled or cut
/// answer) is transient, so the queue runs the scene again; missing or wrong is not.
pub(super) fn scene_file_error(e: crate::artifacts::ArtifactError) -> ErrorDetail {
    use crate::artifacts::ArtifactError;
    match e {
        ArtifactError::Io(message) => ErrorDetail::transient("artifact_io", message),
        ArtifactError::Missing(message) | ArtifactError::Corrupt(message) => {
            artifact_error(message)
        }
    }
}

/// The photo itself, by the same rule as [`scene_file_error`].
pub(super) fn image_file_error(e: crate::artifacts::ArtifactError) -> ErrorDetail {
    use crate::artifacts::ArtifactError;
    match e {
        ArtifactError::Io(message) => ErrorDetail::transient("artifact_io", message),
        ArtifactError::Missing(message) | ArtifactError::Corrupt(message) => image_error(message),
    }
}

pub(super) fn image_error(message: String) -> ErrorDetail {
    ErrorDetail::permanent("image_error", message)
}

pub(super) fn model_error(e: &ModelError) -> ErrorDetail {
    ErrorDetail::new("model_error", e.to_string(), e.is_transient())
}

/// Why an object's pose could not be found: a recorded reason, or a stage that could not
/// run.
pub(super) enum ObjectError {
    Failure(Failure),
    Stage(ErrorDetail),
}

impl From<Failure> for ObjectError {
    fn from(f: Failure) -> Self {
        ObjectError::Failure(f)
    }
}

impl From<ErrorDetail> for ObjectError {
    fn from(e: ErrorDetail) -> Self {
        ObjectError::Stage(e)
    }
}

impl From<crate::matcher::MatcherError> for ObjectError {
    fn from(e: crate::matcher::MatcherError) -> Self {
        match e {
            crate::matcher::MatcherError::Model(e) => model_err(e),
            crate::matcher::MatcherError::Failure(f) => ObjectError::Failure(f),
        }
    }
}

pub(super) fn model_err(e: ModelError) -> ObjectError {
    ObjectError::Stage(model_error(&e))
}

/// An artifact that cannot be read now is the storage's trouble (transient: the job runs
/// again); one that is there but wrong is this object's answer.
pub(super) fn artifact_io(message: String) -> ObjectError {
    ObjectError::Stage(ErrorDetail::transient("artifact_io", message))
}

/// The mesh: missing is `no_mesh`, there but unreadable as a mesh is `mesh_invalid`.
pub(super) fn mesh_error(e: crate::artifacts::ArtifactError) -> ObjectError {
    use crate::artifacts::ArtifactError;
    match e {
        ArtifactError::Missing(message) => Failure::NoMesh { message }.into(),
        ArtifactError::Corrupt(message) => Failure::MeshInvalid { message }.into(),
        ArtifactError::Io(message) => artifact_io(message),
    }
}

/// Matches and elevation files: there but wrong is `artifact_invalid` (it used to read as
/// `no_mesh`).
pub(super) fn side_file_error(e: crate::artifacts::ArtifactError) -> ObjectError {
    use crate::artifacts::ArtifactError;
    match e {
        ArtifactError::Missing(message) | ArtifactError::Corrupt(message) => {
            Failure::ArtifactInvalid { message }.into()
        }
        ArtifactError::Io(message) => artifact_io(message),
    }
}
