//! The review's SQL: images leased like jobs (a token, an expiry, a claim that skips held
//! ones), each change checked against the lease and the image's version in the same
//! transaction that writes it and its event.

use async_trait::async_trait;
use sqlx::Row;

use super::*;
use crate::review::*;

const IMAGE_COLUMNS: &str = "image_id, state, holder, lease_token, lease_expires_ms, version, \
                             discarded, time_ms, min_score";

fn image_row(r: &AnyRow) -> Result<ReviewImageRow> {
    Ok(ReviewImageRow {
        image_id: r.try_get(0)?,
        state: r.try_get(1)?,
        holder: r.try_get(2)?,
        lease_token: r.try_get(3)?,
        lease_expires_ms: r.try_get(4)?,
        version: r.try_get(5)?,
        discarded: r.try_get(6)?,
        time_ms: r.try_get(7)?,
        min_score: r.try_get(8)?,
    })
}

const BOX_COLUMNS: &str =
    "annotation_id, image_id, status, box, pseudo, reason, annotator, edits, score, category_name, \
     unsure";

fn optional_json(what: &'static str, text: Option<String>) -> Result<Option<serde_json::Value>> {
    text.map(|t| parse_json(what, &t)).transpose()
}

fn box_row(r: &AnyRow) -> Result<ReviewBoxRow> {
    Ok(ReviewBoxRow {
        annotation_id: r.try_get(0)?,
        image_id: r.try_get(1)?,
        state: BoxState {
            status: r.try_get(2)?,
            current: optional_json("review box", r.try_get(3)?)?,
            reason: r.try_get(5)?,
            annotator: r.try_get(6)?,
            edits: r.try_get(7)?,
            unsure: r.try_get::<i64, _>(10)? != 0,
        },
        pseudo: optional_json("pseudo box", r.try_get(4)?)?,
        score: r.try_get(8)?,
        category_name: r.try_get(9)?,
    })
}

fn state_json(state: &BoxState) -> Result<String> {
    serde_json::to_string(state).map_err(|e| StoreError::Corrupt {
        what: "review box",
        message: e.to_string(),
    })
}

fn parse_state(text: &str) -> Result<BoxState> {
    serde_json::from_str(text).map_err(|e| StoreError::Corrupt {
        what: "review event",
        message: e.to_string(),
    })
}

/// The image's holder under a live lease of `token` at the version the write names, or why
/// not. On PostgreSQL the image's row stays locked until the transaction ends, so two
/// changes of one image never both pass this check on one version (SQLite's writes are one
/// at a time already).
async fn check_lease(tx: &mut Tx, backend: Backend, write: &ReviewWrite<'_>) -> Result<String> {
    let lock = match backend {
        Backend::Postgres => " FOR UPDATE",
        Backend::Sqlite => "",
    };
    let row = sqlx::query(sqlx::AssertSqlSafe(format!(
        "SELECT version, holder FROM review_images WHERE dataset_id = $1 AND image_id = $2 \
         AND state = 'held' AND lease_token = $3 AND lease_expires_ms >= $4{lock}"
    )))
    .bind(write.dataset)
    .bind(write.image)
    .bind(write.token)
    .bind(write.now_ms)
    .fetch_optional(&mut **tx)
    .await?;
    let Some(row) = row else {
        return Err(StoreError::ReviewLeaseLost { image: write.image });
    };
    let version: i64 = row.try_get(0)?;
    if version != write.version {
        return Err(StoreError::StaleVersion {
            image: write.image,
            given: write.version,
            current: version,
        });
    }
    let holder: Option<String> = row.try_get(1)?;
    Ok(holder.unwrap_or_default())
}

/// Sets a box's state or the image's discard, as `target` says.
async fn set_target(tx: &mut Tx, dataset: i64, image: i64, target: &ReviewTarget) -> Result<()> {
    match target {
        ReviewTarget::Box {
            annotation_id,
            after,
        } => {
            let done = sqlx::query(
                "UPDATE review_boxes SET status = $1, box = $2, reason = $3, annotator = $4, \
                 edits = $5, unsure = $9 WHERE dataset_id = $6 AND annotation_id = $7 \
                 AND image_id = $8",
            )
            .bind(&after.status)
            .bind(after.current.as_ref().map(json_text))
            .bind(&after.reason)
            .bind(&after.annotator)
            .bind(after.edits)
            .bind(dataset)
            .bind(annotation_id)
            .bind(image)
            .bind(i64::from(after.unsure))
            .execute(&mut **tx)
            .await?;
            if done.rows_affected() == 0 {
                return Err(StoreError::NotFound {
                    what: "annotation in this image's review",
                    id: *annotation_id,
                });
            }
        }
        ReviewTarget::Image { discarded } => {
            sqlx::query(
                "UPDATE review_images SET discarded = $1 WHERE dataset_id = $2 AND image_id = $3",
            )
            .bind(discarded)
            .bind(dataset)
            .bind(image)
            .execute(&mut **tx)
            .await?;
        }
    }
    Ok(())
}

/// What `target` holds now, as an event's `before`.
async fn current_of(
    tx: &mut Tx,
    dataset: i64,
    image: i64,
    target: &ReviewTarget,
) -> Result<Option<String>> {
    Ok(match target {
        ReviewTarget::Box { annotation_id, .. } => {
            let row = sqlx::query(sqlx::AssertSqlSafe(format!(
                "SELECT {BOX_COLUMNS} FROM review_boxes WHERE dataset_id = $1 AND annotation_id = $2"
            )))
            .bind(dataset)
            .bind(annotation_id)
            .fetch_optional(&mut **tx)
            .await?;
            match row {
                Some(r) => Some(state_json(&box_row(&r)?.state)?),
                None => None,
            }
        }
        ReviewTarget::Image { .. } => {
            let row = sqlx::query(
                "SELECT discarded FROM review_images WHERE dataset_id = $1 AND image_id = $2",
            )
            .bind(dataset)
            .bind(image)
            .fetch_optional(&mut **tx)
            .await?;
            let discarded: Option<String> = match row {
                Some(r) => r.try_get(0)?,
                None => None,
            };
            Some(serde_json::json!({ "discarded": discarded }).to_string())
        }
    })
}

fn target_json(target: &ReviewTarget) -> Result<String> {
    match target {
        ReviewTarget::Box { after, .. } => state_json(after),
        ReviewTarget::Image { discarded } => {
            Ok(serde_json::json!({ "discarded": discarded }).to_string())
        }
    }
}

/// The target an event's JSON (`before` or `after`) sets back.
fn target_from(annotation_id: Option<i64>, text: &str) -> Result<ReviewTarget> {
    match annotation_id {
        Some(annotation_id) => Ok(ReviewTarget::Box {
            annotation_id,
            after: parse_state(text)?,
        }),
        None => {
            let v = parse_json("review event", text)?;
            Ok(ReviewTarget::Image {
                discarded: v["discarded"].as_str().map(str::to_string),
            })
        }
    }
}

#[allow(clippy::too_many_arguments)]
async fn record_event(
    tx: &mut Tx,
    write: &ReviewWrite<'_>,
    annotator: &str,
    annotation_id: Option<i64>,
    action: &str,
    before: Option<&str>,
    after: Option<&str>,
    version: i64,
    target_event: Option<i64>,
) -> Result<()> {
    sqlx::query(
        "INSERT INTO review_events (dataset_id, image_id, annotation_id, annotator, at_ms, \
         action, before_json, after_json, version, target) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10)",
    )
    .bind(write.dataset)
    .bind(write.image)
    .bind(annotation_id)
    .bind(annotator)
    .bind(write.now_ms)
    .bind(action)
    .bind(before)
    .bind(after)
    .bind(version)
    .bind(target_event)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

async fn bump_version(tx: &mut Tx, write: &ReviewWrite<'_>) -> Result<i64> {
    let next = write.version + 1;
    sqlx::query("UPDATE review_images SET version = $1 WHERE dataset_id = $2 AND image_id = $3")
        .bind(next)
        .bind(write.dataset)
        .bind(write.image)
        .execute(&mut **tx)
        .await?;
    Ok(next)
}

/// Writes a change checked by [`check_lease`] in the same transaction: the target, the
/// event with what it replaced, and the image's next version.
async fn apply_change(
    tx: &mut Tx,
    write: &ReviewWrite<'_>,
    holder: &str,
    target: &ReviewTarget,
) -> Result<i64> {
    let before = current_of(tx, write.dataset, write.image, target).await?;
    set_target(tx, write.dataset, write.image, target).await?;
    // A new change clears what redo could have brought back.
    sqlx::query(
        "UPDATE review_events SET undone = 2 WHERE dataset_id = $1 AND image_id = $2 \
         AND undone = 1",
    )
    .bind(write.dataset)
    .bind(write.image)
    .execute(&mut **tx)
    .await?;
    let version = bump_version(tx, write).await?;
    let (annotation_id, action) = match target {
        ReviewTarget::Box {
            annotation_id,
            after,
        } => (Some(*annotation_id), after.status.clone()),
        ReviewTarget::Image { discarded } => (
            None,
            if discarded.is_some() {
                "discard".to_string()
            } else {
                "restore".to_string()
            },
        ),
    };
    let after = target_json(target)?;
    record_event(
        tx,
        write,
        holder,
        annotation_id,
        &action,
        before.as_deref(),
        Some(&after),
        version,
        None,
    )
    .await?;
    Ok(version)
}

/// The events undo and redo act on: changes, not undos or redos themselves.
const CHANGES: &str = "action NOT IN ('undo', 'redo')";

#[async_trait]
impl Review for SqlStore {
    async fn open_review(&self, dataset: i64, images: &[NewReviewImage]) -> Result<i64> {
        let mut tx = self.begin_write().await?;
        let mut added = 0;
        for image in images {
            let inserted = sqlx::query(
                "INSERT INTO review_images (dataset_id, image_id, state, min_score, category) \
                 VALUES ($1, $2, 'open', $3, $4) ON CONFLICT (dataset_id, image_id) DO NOTHING",
            )
            .bind(dataset)
            .bind(image.image_id)
            .bind(image.min_score)
            .bind(&image.category)
            .execute(&mut *tx)
            .await?;
            added += inserted.rows_affected() as i64;
            for b in &image.boxes {
                let state = BoxState {
                    status: "pseudo".into(),
                    current: b.pseudo.clone(),
                    reason: None,
                    annotator: None,
                    edits: 0,
                    unsure: false,
                };
                sqlx::query(
                    "INSERT INTO review_boxes (dataset_id, annotation_id, image_id, status, box, \
                     pseudo, edits, score, category_name) VALUES ($1, $2, $3, $4, $5, $6, 0, $7, $8) \
                     ON CONFLICT (dataset_id, annotation_id) DO NOTHING",
                )
                .bind(dataset)
                .bind(b.annotation_id)
                .bind(image.image_id)
                .bind(&state.status)
                .bind(b.pseudo.as_ref().map(json_text))
                .bind(b.pseudo.as_ref().map(json_text))
                .bind(b.score)
                .bind(&b.category_name)
                .execute(&mut *tx)
                .await?;
            }
        }
        tx.commit().await?;
        Ok(added)
    }

    async fn claim_review(
        &self,
        dataset: i64,
        annotator: &str,
        order: ClaimOrder,
        lease_ms: i64,
        now_ms: i64,
    ) -> Result<Option<ReviewImageRow>> {
        let order_by = match order {
            ClaimOrder::Score => {
                "CASE WHEN min_score IS NULL THEN 1 ELSE 0 END, min_score, image_id"
            }
            ClaimOrder::Category => {
                "category, CASE WHEN min_score IS NULL THEN 1 ELSE 0 END, min_score, image_id"
            }
            ClaimOrder::Image | ClaimOrder::Only(_) | ClaimOrder::Reopen(_) => "image_id",
        };
        // Which image, when one is named; `$6` is bound to it (and to -1 otherwise, unused).
        let (only, only_id) = match order {
            ClaimOrder::Only(image) | ClaimOrder::Reopen(image) => (" AND image_id = $6", image),
            _ => (" AND $6 = $6", -1),
        };
        let lock = match self.backend {
            Backend::Postgres => " FOR UPDATE SKIP LOCKED",
            Backend::Sqlite => "",
        };
        let free = match order {
            ClaimOrder::Reopen(_) => {
                "(state IN ('open', 'done') OR (state = 'held' AND lease_expires_ms < $5))"
            }
            _ => "(state = 'open' OR (state = 'held' AND lease_expires_ms < $5))",
        };
        let text = format!(
            "UPDATE review_images SET state = 'held', holder = $1, lease_token = $2, \
             lease_expires_ms = $3 WHERE dataset_id = $4 AND {free} AND image_id = \
             (SELECT image_id FROM review_images WHERE dataset_id = $4 AND {free}{only} \
              ORDER BY {order_by} LIMIT 1{lock}) RETURNING {IMAGE_COLUMNS}"
        );
        let mut tx = self.begin_write().await?;
        let row = sqlx::query(sqlx::AssertSqlSafe(text))
            .bind(annotator)
            .bind(crate::new_token())
            .bind(now_ms.saturating_add(lease_ms))
            .bind(dataset)
            .bind(now_ms)
            .bind(only_id)
            .fetch_optional(&mut *tx)
            .await?;
        tx.commit().await?;
        row.as_ref().map(image_row).transpose()
    }

    async fn renew_review(
        &self,
        dataset: i64,
        image: i64,
        token: &str,
        lease_ms: i64,
        now_ms: i64,
    ) -> Result<i64> {
        let until = now_ms.saturating_add(lease_ms);
        let done = sqlx::query(
            "UPDATE review_images SET lease_expires_ms = $1 WHERE dataset_id = $2 \
             AND image_id = $3 AND state = 'held' AND lease_token = $4 AND lease_expires_ms >= $5",
        )
        .bind(until)
        .bind(dataset)
        .bind(image)
        .bind(token)
        .bind(now_ms)
        .execute(&self.pool)
        .await?;
        if done.rows_affected() == 0 {
            return Err(StoreError::ReviewLeaseLost { image });
        }
        Ok(until)
    }

    async fn review_image(&self, dataset: i64, image: i64) -> Result<ReviewImage> {
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {IMAGE_COLUMNS} FROM review_images WHERE dataset_id = $1 AND image_id = $2"
        )))
        .bind(dataset)
        .bind(image)
        .fetch_optional(&self.reads)
        .await?
        .ok_or(StoreError::NotFound {
            what: "image under review",
            id: image,
        })?;
        let boxes = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {BOX_COLUMNS} FROM review_boxes WHERE dataset_id = $1 AND image_id = $2 \
             ORDER BY annotation_id"
        )))
        .bind(dataset)
        .bind(image)
        .fetch_all(&self.reads)
        .await?
        .iter()
        .map(box_row)
        .collect::<Result<Vec<_>>>()?;
        let count = |undone: i64| {
            sqlx::query(sqlx::AssertSqlSafe(format!(
                "SELECT COUNT(*) FROM review_events WHERE dataset_id = $1 AND image_id = $2 \
                 AND undone = $3 AND {CHANGES}"
            )))
            .bind(dataset)
            .bind(image)
            .bind(undone)
        };
        let live: i64 = count(0).fetch_one(&self.reads).await?.try_get(0)?;
        let undone: i64 = count(1).fetch_one(&self.reads).await?.try_get(0)?;
        Ok(ReviewImage {
            image: image_row(&row)?,
            boxes,
            can_undo: live > 0,
            can_redo: undone > 0,
        })
    }

    async fn change_review(&self, write: &ReviewWrite<'_>, target: &ReviewTarget) -> Result<i64> {
        let mut tx = self.begin_write().await?;
        let holder = check_lease(&mut tx, self.backend, write).await?;
        let version = apply_change(&mut tx, write, &holder, target).await?;
        tx.commit().await?;
        Ok(version)
    }

    async fn change_box(
        &self,
        write: &ReviewWrite<'_>,
        annotation_id: i64,
        build: &BoxChange<'_>,
    ) -> Result<i64> {
        let mut tx = self.begin_write().await?;
        let holder = check_lease(&mut tx, self.backend, write).await?;
        // A discarded image leaves the export whole: its boxes change only once it is back.
        let discarded: Option<String> = sqlx::query_scalar(
            "SELECT discarded FROM review_images WHERE dataset_id = $1 AND image_id = $2",
        )
        .bind(write.dataset)
        .bind(write.image)
        .fetch_one(&mut *tx)
        .await?;
        if let Some(reason) = discarded {
            return Err(StoreError::ChangeRefused(ChangeRefused {
                code: "discarded",
                message: format!(
                    "image {} is discarded ({reason}): take it back before changing its boxes",
                    write.image
                ),
            }));
        }
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {BOX_COLUMNS} FROM review_boxes WHERE dataset_id = $1 AND image_id = $2 \
             AND annotation_id = $3"
        )))
        .bind(write.dataset)
        .bind(write.image)
        .bind(annotation_id)
        .fetch_optional(&mut *tx)
        .await?
        .ok_or(StoreError::NotFound {
            what: "annotation in this image's review",
            id: annotation_id,
        })?;
        let after = build(&box_row(&row)?, &holder)?;
        let target = ReviewTarget::Box {
            annotation_id,
            after,
        };
        let version = apply_change(&mut tx, write, &holder, &target).await?;
        tx.commit().await?;
        Ok(version)
    }

    async fn undo_review(&self, write: &ReviewWrite<'_>, redo: bool) -> Result<i64> {
        let mut tx = self.begin_write().await?;
        let holder = check_lease(&mut tx, self.backend, write).await?;
        // Undone changes are a suffix of the history: redo takes its first, undo the last in force.
        let (want, order) = if redo { (1, "ASC") } else { (0, "DESC") };
        let row = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT id, annotation_id, before_json, after_json FROM review_events \
             WHERE dataset_id = $1 AND image_id = $2 AND undone = $3 AND {CHANGES} \
             ORDER BY id {order} LIMIT 1"
        )))
        .bind(write.dataset)
        .bind(write.image)
        .bind(want)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            tx.commit().await?;
            return Ok(write.version);
        };
        let id: i64 = row.try_get(0)?;
        let annotation_id: Option<i64> = row.try_get(1)?;
        let before: Option<String> = row.try_get(2)?;
        let after: Option<String> = row.try_get(3)?;
        let (restore, now_is) = if redo {
            (after.clone(), before.clone())
        } else {
            (before.clone(), after.clone())
        };
        let Some(restore) = restore else {
            return Err(StoreError::Corrupt {
                what: "review event",
                message: format!("event {id} has nothing to restore"),
            });
        };
        set_target(
            &mut tx,
            write.dataset,
            write.image,
            &target_from(annotation_id, &restore)?,
        )
        .await?;
        sqlx::query("UPDATE review_events SET undone = $1 WHERE id = $2")
            .bind(if redo { 0 } else { 1 })
            .bind(id)
            .execute(&mut *tx)
            .await?;
        let version = bump_version(&mut tx, write).await?;
        record_event(
            &mut tx,
            write,
            &holder,
            annotation_id,
            if redo { "redo" } else { "undo" },
            now_is.as_deref(),
            Some(&restore),
            version,
            Some(id),
        )
        .await?;
        tx.commit().await?;
        Ok(version)
    }

    async fn submit_review(&self, write: &ReviewWrite<'_>, time_ms: i64) -> Result<()> {
        let mut tx = self.begin_write().await?;
        check_lease(&mut tx, self.backend, write).await?;
        // The image's time saturates (far beyond any review) instead of overflowing.
        let least = match self.backend {
            Backend::Postgres => "LEAST",
            Backend::Sqlite => "MIN",
        };
        sqlx::query(sqlx::AssertSqlSafe(format!(
            "UPDATE review_images SET state = 'done', lease_token = NULL, lease_expires_ms = NULL, \
             time_ms = {least}(time_ms + $1, 4000000000000000), version = version + 1 \
             WHERE dataset_id = $2 AND image_id = $3"
        )))
        .bind(time_ms.max(0))
        .bind(write.dataset)
        .bind(write.image)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(())
    }

    async fn review_rows(&self, dataset: i64) -> Result<(Vec<ReviewImageRow>, Vec<ReviewBoxRow>)> {
        let images = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {IMAGE_COLUMNS} FROM review_images WHERE dataset_id = $1 ORDER BY image_id"
        )))
        .bind(dataset)
        .fetch_all(&self.reads)
        .await?
        .iter()
        .map(image_row)
        .collect::<Result<Vec<_>>>()?;
        let boxes = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {BOX_COLUMNS} FROM review_boxes WHERE dataset_id = $1 ORDER BY annotation_id"
        )))
        .bind(dataset)
        .fetch_all(&self.reads)
        .await?
        .iter()
        .map(box_row)
        .collect::<Result<Vec<_>>>()?;
        Ok((images, boxes))
    }

    async fn review_events(&self, dataset: i64) -> Result<Vec<ReviewEventRow>> {
        sqlx::query(
            "SELECT id, image_id, annotation_id, annotator, at_ms, action, before_json, \
             after_json, version, undone FROM review_events WHERE dataset_id = $1 ORDER BY id",
        )
        .bind(dataset)
        .fetch_all(&self.reads)
        .await?
        .iter()
        .map(|r| {
            Ok(ReviewEventRow {
                id: r.try_get(0)?,
                image_id: r.try_get(1)?,
                annotation_id: r.try_get(2)?,
                annotator: r.try_get(3)?,
                at_ms: r.try_get(4)?,
                action: r.try_get(5)?,
                before: optional_json("review event", r.try_get(6)?)?,
                after: optional_json("review event", r.try_get(7)?)?,
                version: r.try_get(8)?,
                undone: r.try_get(9)?,
            })
        })
        .collect()
    }
}
