//! The review's rows: images leased to annotators, each box's reviewed state, and the
//! events every change leaves. The store keeps them and enforces the lease and the version;
//! what a change means (a box accepted, refined, rejected) the caller decides.

use async_trait::async_trait;
use serde::{Deserialize, Serialize};

use crate::Result;

/// An image as it enters the review, with every annotation of it (boxed or not).
#[derive(Debug, Clone, PartialEq)]
pub struct NewReviewImage {
    pub image_id: i64,
    /// The lowest score of its boxes (the default review order).
    pub min_score: Option<f64>,
    /// Its first box's category (the category order).
    pub category: Option<String>,
    pub boxes: Vec<NewReviewBox>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct NewReviewBox {
    pub annotation_id: i64,
    /// The pipeline's box as JSON (the API's `CameraBox`); `None`: no box yet.
    pub pseudo: Option<serde_json::Value>,
    pub score: Option<f64>,
    pub category_name: String,
}

/// A box's reviewed state: what an event's before and after hold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxState {
    /// `pseudo`, `accepted`, `refined`, `rejected`, `added`.
    pub status: String,
    /// The box now, as JSON (the API's `CameraBox`).
    #[serde(rename = "box")]
    pub current: Option<serde_json::Value>,
    pub reason: Option<String>,
    pub annotator: Option<String>,
    pub edits: i64,
    /// Flagged by an annotator as unsure, for a second look (any status).
    #[serde(default)]
    pub unsure: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ReviewImageRow {
    pub image_id: i64,
    /// `open`, `held`, `done`.
    pub state: String,
    pub holder: Option<String>,
    pub lease_token: Option<String>,
    pub lease_expires_ms: Option<i64>,
    pub version: i64,
    pub discarded: Option<String>,
    pub time_ms: i64,
    pub min_score: Option<f64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ReviewBoxRow {
    pub annotation_id: i64,
    pub image_id: i64,
    pub state: BoxState,
    /// The pipeline's box as it entered the review, its score and category.
    pub pseudo: Option<serde_json::Value>,
    pub score: Option<f64>,
    pub category_name: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ReviewEventRow {
    pub id: i64,
    pub image_id: i64,
    pub annotation_id: Option<i64>,
    pub annotator: String,
    pub at_ms: i64,
    pub action: String,
    pub before: Option<serde_json::Value>,
    pub after: Option<serde_json::Value>,
    pub version: i64,
    /// 0 in force, 1 undone, 2 dropped (undone, then a new change cleared redo).
    pub undone: i64,
}

/// One image's review: the image, its boxes, and whether undo and redo have work.
#[derive(Debug, Clone, PartialEq)]
pub struct ReviewImage {
    pub image: ReviewImageRow,
    pub boxes: Vec<ReviewBoxRow>,
    pub can_undo: bool,
    pub can_redo: bool,
}

/// What a change sets: one box's state, or the image's discard.
#[derive(Debug, Clone, PartialEq)]
pub enum ReviewTarget {
    Box {
        annotation_id: i64,
        after: BoxState,
    },
    /// `Some(reason)` discards the image, `None` takes it back.
    Image {
        discarded: Option<String>,
    },
}

/// Which image changes, under which lease and version. Who changes it is the lease's
/// holder, as the changing transaction reads it.
#[derive(Debug, Clone, PartialEq)]
pub struct ReviewWrite<'a> {
    pub dataset: i64,
    pub image: i64,
    pub token: &'a str,
    /// The version the change was made on; the store refuses it on another.
    pub version: i64,
    pub now_ms: i64,
}

/// Why a change does not apply to the box as it is (a box to accept that is not there).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct ChangeRefused {
    /// A stable code for clients (`no_box`, `has_box`, ...).
    pub code: &'static str,
    pub message: String,
}

/// Makes a box's new state from the box as the changing transaction reads it (after the
/// lease and the version are checked) and the name of the lease's holder.
pub type BoxChange<'a> =
    dyn Fn(&ReviewBoxRow, &str) -> std::result::Result<BoxState, ChangeRefused> + Send + Sync + 'a;

/// The order claims hand out images in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClaimOrder {
    Score,
    Category,
    Image,
    /// This image only, if it is free (a tool importing its edits, an annotator going
    /// back to one).
    Only(i64),
    /// This image only, if nobody holds it, submitted or not: an annotator correcting an
    /// image already submitted. It is done again when submitted again.
    Reopen(i64),
}

/// The review's side of the store. Every change is durable before it returns, and names
/// the image's lease token and version: a lost lease or a stale version is refused
/// ([`crate::StoreError::LeaseLost`], [`crate::StoreError::StaleVersion`]).
#[async_trait]
pub trait Review: Send + Sync {
    /// Enters images and their boxes into the review; those already in stay as they are.
    /// Returns how many images were added.
    async fn open_review(&self, dataset: i64, images: &[NewReviewImage]) -> Result<i64>;
    /// Leases the next open image (or one whose lease ran out) to `annotator`.
    async fn claim_review(
        &self,
        dataset: i64,
        annotator: &str,
        order: ClaimOrder,
        lease_ms: i64,
        now_ms: i64,
    ) -> Result<Option<ReviewImageRow>>;
    /// Extends the lease; returns when it now ends.
    async fn renew_review(
        &self,
        dataset: i64,
        image: i64,
        token: &str,
        lease_ms: i64,
        now_ms: i64,
    ) -> Result<i64>;
    async fn review_image(&self, dataset: i64, image: i64) -> Result<ReviewImage>;
    /// Applies a change; returns the image's new version.
    async fn change_review(&self, write: &ReviewWrite<'_>, target: &ReviewTarget) -> Result<i64>;
    /// Changes one box by what `build` makes of it as this transaction reads it: a change
    /// is always made on the state whose version it names, never on an earlier read (two
    /// changes sent at once, at v and v+1, leave both in force). Returns the new version;
    /// a refusal of `build` is [`crate::StoreError::ChangeRefused`] and changes nothing.
    async fn change_box(
        &self,
        write: &ReviewWrite<'_>,
        annotation_id: i64,
        build: &BoxChange<'_>,
    ) -> Result<i64>;
    /// Takes back the latest change in force (`redo == false`) or puts back the latest one
    /// undone; returns the new version. Nothing to do is not an error: the version stays.
    async fn undo_review(&self, write: &ReviewWrite<'_>, redo: bool) -> Result<i64>;
    /// Done with the image: it leaves the lease and is counted reviewed.
    async fn submit_review(&self, write: &ReviewWrite<'_>, time_ms: i64) -> Result<()>;
    /// Every image and box of the dataset's review (export and report).
    async fn review_rows(&self, dataset: i64) -> Result<(Vec<ReviewImageRow>, Vec<ReviewBoxRow>)>;
    async fn review_events(&self, dataset: i64) -> Result<Vec<ReviewEventRow>>;
}
