// The review page in a real browser, checked against the store through the JSON API: a key
// nudges the stored box by exactly the step, a corner dragged in a view changes exactly the
// dimensions it should, reject / undo / redo / accept / fit / discard land as events, two
// browser contexts (two annotators) never hold one image, a click selects a box, one typed
// field changes one quantity, a reject's reason does not stick, unseen boxes are said
// before a submit, going back keeps the held image's lease and a submitted image can be
// reopened, and the refined export reflects all of it. Saves screenshots.
//   node review.mjs BASE_URL ADMIN_TOKEN ANNOTATOR_TOKEN DATASET_ID ARTIFACTS_DIR
import { chromium } from "playwright-core";

const [base, adminToken, annotatorToken, datasetArg, artifacts] = process.argv.slice(2);
if (!artifacts) {
  console.error("usage: node review.mjs BASE_URL ADMIN_TOKEN ANNOTATOR_TOKEN DATASET_ID ARTIFACTS_DIR");
  process.exit(2);
}
const dataset = Number(datasetArg);

async function api(path, options = {}) {
  const headers = Object.assign({ Authorization: "Bearer " + adminToken }, options.headers || {});
  if (options.json !== undefined) {
    headers["Content-Type"] = "application/json";
    options = Object.assign({ method: "POST", body: JSON.stringify(options.json) }, options);
  }
  const response = await fetch(base + path, Object.assign({}, options, { headers }));
  if (!response.ok) throw new Error(`${path}: HTTP ${response.status}: ${await response.text()}`);
  return response.status === 204 ? null : response.json();
}

function expect(condition, message) {
  if (!condition) throw new Error("review check failed: " + message);
}
function close(a, b, tol, what) {
  const d = Math.abs(a - b);
  expect(d <= tol, `${what}: ${a} vs ${b} (off by ${d}, tolerance ${tol})`);
}
const col = (R, i) => [R[0][i], R[1][i], R[2][i]];
const matMul = (A, B) => A.map((row) => [0, 1, 2].map((j) => row[0] * B[0][j] + row[1] * B[1][j] + row[2] * B[2][j]));

const review = (image) => api(`/v1/datasets/${dataset}/review/images/${image}`);
const stored = async (image, annotation) => (await review(image)).boxes.find((b) => b.annotation_id === annotation);

const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: [
    "--headless", "--no-sandbox", "--disable-quic", "--no-first-run", "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader", "--disable-background-networking", "--disable-component-update", "--disable-sync",
  ],
});
const problems = [];

async function annotatorPage(name, image) {
  const context = await browser.newContext({ viewport: { width: 1400, height: 900 } });
  const page = await context.newPage();
  page.on("pageerror", (e) => problems.push(`${name}: page error: ${e.message}`));
  page.on("console", (m) => { if (m.type() === "error") problems.push(`${name}: console: ${m.text()}`); });
  await page.addInitScript((t) => localStorage.setItem("la3d-token", t), annotatorToken);
  await page.goto(`${base}/review?dataset=${dataset}&annotator=${name}${image ? `&image=${image}` : ""}`);
  await page.waitForSelector('body[data-ready="true"]', { timeout: 30000 });
  return page;
}
const shown = async (page) => page.evaluate(() => Object.assign({}, document.body.dataset));
// Waits for the page's changes to be answered by the store, and for the version it shows.
async function settled(page, version) {
  try {
    await page.waitForFunction((v) => document.body.dataset.pending === "0" && Number(document.body.dataset.version) >= v,
      version, { timeout: 20000 });
  } catch (e) {
    const said = await page.textContent("#banner");
    throw new Error(`the page did not reach version ${version}: ${said || e.message}`);
  }
}

try {
  // A opens, by the page's `image=` link, the image with the most boxes (the checks below
  // need three); B takes the next in the order.
  const pseudo = await api(`/v1/datasets/${dataset}/export`);
  const cocoOf = new Map(pseudo.images.map((i) => [i.id, i.coco_image_id]));
  const counts = new Map();
  for (const x of pseudo.annotations) counts.set(cocoOf.get(x.image_id), (counts.get(cocoOf.get(x.image_id)) || 0) + 1);
  const busiest = [...counts.entries()].sort((p, q) => q[1] - p[1] || p[0] - q[0])[0][0];
  const a = await annotatorPage("ann-a", busiest);
  const b = await annotatorPage("ann-b");
  const sa = await shown(a), sb = await shown(b);
  const imageA = Number(sa.image), imageB = Number(sb.image);
  expect(imageA === busiest, `the page opened the image its link names (${imageA}, not ${busiest})`);
  expect(imageA !== imageB, `two annotators hold one image (${imageA})`);
  expect((await review(imageA)).holder === "ann-a" && (await review(imageB)).holder === "ann-b",
    "each image is held by the annotator whose page shows it");
  expect(Number(sa.points) > 1000, `the point map has points (${sa.points})`);
  console.log(`review: point map of image ${imageA}: ${sa.points} points in ${sa.pointsMs} ms (load, parse, upload)`);
  // B's page, with B's lease, cannot change A's image.
  const foreign = await b.evaluate(async ([d, image]) => {
    const lease = JSON.parse(sessionStorage.getItem("la3d-review-lease"));
    const r = await fetch(`/v1/datasets/${d}/review/images/${image}/changes`, {
      method: "POST",
      headers: { "Content-Type": "application/json", Authorization: "Bearer " + localStorage.getItem("la3d-token") },
      body: JSON.stringify({ token: lease.token, version: 0, change: { action: "undo" } }),
    });
    return [r.status, (await r.json()).error.code];
  }, [dataset, imageA]);
  expect(foreign[0] === 409 && foreign[1] === "lease_lost", `B's lease on A's image: ${foreign}`);
  // The browser logs that refusal; it is the one expected.
  const refusal = problems.findIndex((p) => p.startsWith("ann-b: console:") && p.includes("409"));
  if (refusal >= 0) problems.splice(refusal, 1);

  // A nudge by key moves the stored box by exactly the step along the box's own axis.
  const first = Number(sa.selected);
  let before = await stored(imageA, first);
  let version = (await review(imageA)).version;
  const steps = [["d", 0, 0.05], ["Alt+d", 0, 0.005], ["Shift+w", 2, 0.25], ["r", 1, -0.05]];
  for (const [key, axis, step] of steps) {
    await a.keyboard.press(key);
    version += 1;
    await settled(a, version);
    const after = await stored(imageA, first);
    for (let i = 0; i < 3; i++) {
      close(after.box.center_cam[i], before.box.center_cam[i] + step * col(before.box.R_cam, axis)[i], 1e-12, `${key}: centre ${i}`);
    }
    expect(JSON.stringify(after.box.dimensions) === JSON.stringify(before.box.dimensions), `${key} keeps the dimensions`);
    expect(JSON.stringify(after.box.R_cam) === JSON.stringify(before.box.R_cam), `${key} keeps the rotation`);
    expect(after.status === "refined" && after.annotator === "ann-a", `${key}: refined by ann-a`);
    before = after;
  }
  // Rotate about up: R Ry(5 degrees).
  await a.keyboard.press("z");
  await settled(a, ++version);
  {
    const after = await stored(imageA, first);
    const t = (5 * Math.PI) / 180;
    const expected = matMul(before.box.R_cam, [[Math.cos(t), 0, Math.sin(t)], [0, 1, 0], [-Math.sin(t), 0, Math.cos(t)]]);
    for (let i = 0; i < 3; i++) for (let j = 0; j < 3; j++) close(after.box.R_cam[i][j], expected[i][j], 1e-12, `rotation ${i}${j}`);
    before = after;
  }

  // One numeric field: its quantity is what was typed, the other eight keep the stored
  // box's full precision (the fields show them rounded).
  {
    const typed = Number((before.box.dimensions[2] + 0.1234).toFixed(4));
    await a.locator('[data-f="l"]').fill(String(typed));
    await a.evaluate(() => document.activeElement.blur());
    await settled(a, ++version);
    const after = await stored(imageA, first);
    close(after.box.dimensions[2], typed, 1e-12, "the typed length");
    for (let i = 0; i < 2; i++) close(after.box.dimensions[i], before.box.dimensions[i], 1e-12, `dimension ${i} kept`);
    for (let i = 0; i < 3; i++) close(after.box.center_cam[i], before.box.center_cam[i], 1e-12, `centre ${i} kept`);
    for (let i = 0; i < 3; i++) for (let j = 0; j < 3; j++) close(after.box.R_cam[i][j], before.box.R_cam[i][j], 1e-12, `R ${i}${j} kept`);
    before = after;
  }

  // Drag the front view's (+x, +y) corner by (30, 20) px: l and h grow by 30 and 20 px at
  // the view's scale, w stays, the centre moves half of it along the box's x and y.
  const view = a.locator("#view-front");
  const rect = await view.boundingBox();
  const frame = await view.evaluate((c) => ({ s: Number(c.dataset.scale), cx: Number(c.dataset.cx), cy: Number(c.dataset.cy) }));
  const [w0, h0, l0] = before.box.dimensions;
  const x0 = rect.x + frame.cx + (frame.s * l0) / 2, y0 = rect.y + frame.cy + (frame.s * h0) / 2;
  await a.mouse.move(x0, y0);
  await a.mouse.down();
  await a.mouse.move(x0 + 15, y0 + 10, { steps: 3 });
  await a.mouse.move(x0 + 30, y0 + 20, { steps: 3 });
  await a.mouse.up();
  await settled(a, ++version);
  {
    const after = await stored(imageA, first);
    const [w1, h1, l1] = after.box.dimensions;
    close(l1, l0 + 30 / frame.s, 1e-9, "dragged corner: l");
    close(h1, h0 + 20 / frame.s, 1e-9, "dragged corner: h");
    close(w1, w0, 1e-12, "dragged corner: w");
    const shift = [0, 1, 2].map((i) => col(before.box.R_cam, 0)[i] * (15 / frame.s) + col(before.box.R_cam, 1)[i] * (10 / frame.s));
    for (let i = 0; i < 3; i++) close(after.box.center_cam[i], before.box.center_cam[i] + shift[i], 1e-9, `dragged corner: centre ${i}`);
    before = after;
  }
  await a.screenshot({ path: `${artifacts}/review.png` });

  // The next box: rejected as a depiction, undone, redone.
  const withBoxes = (await review(imageA)).boxes.filter((x) => x.box);
  expect(withBoxes.length >= 3, `image ${imageA} has three boxes to review (${withBoxes.length})`);
  const pick = async (id) => {
    for (let i = 0; i < 20 && Number((await shown(a)).selected) !== id; i++) await a.keyboard.press("Tab");
    expect(Number((await shown(a)).selected) === id, `Tab reaches box ${id}`);
  };
  const [second, third] = withBoxes.filter((x) => x.annotation_id !== first).map((x) => x.annotation_id);
  await pick(second);
  await a.selectOption("#reject-reason", "depiction");
  await a.fill("#reject-text", "a poster");
  await a.evaluate(() => document.activeElement.blur());
  await a.keyboard.press("x");
  await settled(a, ++version);
  let s2 = await stored(imageA, second);
  expect(s2.status === "rejected" && s2.reason === "depiction: a poster", `rejected as a depiction: ${s2.status} ${s2.reason}`);
  // The reason and the note were that box's: the next box starts from none.
  await a.keyboard.press("Tab");
  expect(await a.inputValue("#reject-reason") === "reflection" && await a.inputValue("#reject-text") === "",
    "the reject's reason and note do not stick to the next box");
  await a.keyboard.press("Shift+Tab");
  expect(Number((await shown(a)).selected) === second, "Shift+Tab goes back to the rejected box");
  await a.keyboard.press("Control+z");
  await settled(a, ++version);
  s2 = await stored(imageA, second);
  expect(s2.status === "pseudo", `undo takes the reject back: ${s2.status}`);
  await a.keyboard.press("Control+y");
  await settled(a, ++version);
  s2 = await stored(imageA, second);
  expect(s2.status === "rejected", `redo puts it back: ${s2.status}`);

  // The rejected box flagged unsure and back: the flag is stored, the status kept.
  await a.keyboard.press("u");
  await settled(a, ++version);
  s2 = await stored(imageA, second);
  expect(s2.unsure === true && s2.status === "rejected", `u flags it unsure: ${s2.unsure} ${s2.status}`);
  expect((await a.textContent(`#boxes li[data-annotation="${second}"]`)).includes("unsure"), "the list says unsure");
  await a.keyboard.press("u");
  await settled(a, ++version);
  expect((await stored(imageA, second)).unsure === false, "u again takes the flag off");

  // The third: fitted to its points, then accepted.
  await pick(third);
  const t0 = await stored(imageA, third);
  await a.keyboard.press("g");
  await settled(a, ++version);
  const t1 = await stored(imageA, third);
  expect(t1.status === "refined", `fit refines the box: ${t1.status}`);
  expect(JSON.stringify(t1.box) !== JSON.stringify(t0.box), "fit changed the box");
  await a.keyboard.press("Enter");
  await settled(a, ++version);
  expect((await stored(imageA, third)).status === "refined", "accepting a refined box keeps it refined");
  let finalA = await review(imageA);

  // A click on a box in the image panel selects it (the smallest box under the pointer).
  const drawn = await shown(a);
  const onImage = JSON.parse(drawn.onImage);
  const target = onImage.filter((o) => o.id !== Number(drawn.selected))
    .sort((p, q) => (p.rect[2] - p.rect[0]) * (p.rect[3] - p.rect[1]) - (q.rect[2] - q.rect[0]) * (q.rect[3] - q.rect[1]))[0];
  expect(target, "another box is drawn on the image");
  const canvasAt = await a.locator("#image").boundingBox();
  await a.mouse.click(canvasAt.x + (target.rect[0] + target.rect[2]) / 2, canvasAt.y + (target.rect[1] + target.rect[3]) / 2);
  expect(Number((await shown(a)).selected) === target.id, `a click on box ${target.id} in the image selects it`);
  // And on a box's edge in the scene: one of another box, far from every other box's edges.
  {
    const segments = JSON.parse(await a.locator("#scene3d").getAttribute("data-segments"));
    const now = Number((await shown(a)).selected);
    const dist = (p, g) => {
      const [dx, dy] = [g[3] - g[1], g[4] - g[2]];
      const t = Math.max(0, Math.min(1, ((p[0] - g[1]) * dx + (p[1] - g[2]) * dy) / Math.max(1e-9, dx * dx + dy * dy)));
      return Math.hypot(p[0] - g[1] - t * dx, p[1] - g[2] - t * dy);
    };
    const host = await a.locator("#scene3d").boundingBox();
    const inside = (p) => p[0] > 5 && p[1] > 25 && p[0] < host.width - 5 && p[1] < host.height - 5;
    const pick = segments.map((g) => ({ id: g[0], at: [(g[1] + g[3]) / 2, (g[2] + g[4]) / 2] }))
      .find((c) => c.id !== now && inside(c.at) && segments.every((g) => g[0] === c.id || dist(c.at, g) > 12));
    expect(pick, "an edge of another box stands clear in the scene");
    await a.mouse.click(host.x + pick.at[0], host.y + pick.at[1]);
    expect(Number((await shown(a)).selected) === pick.id, `a click on box ${pick.id}'s edge in the scene selects it`);
  }
  // Point size and colour by depth.
  await a.locator("#point-size").fill("5");
  await a.locator("#depth-colour").check();
  const styled = await shown(a);
  expect(styled.pointSize === "5" && styled.depthColour === "true", `point size and depth colours: ${styled.pointSize} ${styled.depthColour}`);
  await a.screenshot({ path: `${artifacts}/review-depth-colours.png` });
  await a.evaluate(() => document.activeElement.blur());

  // Submit and take the next image (said first if boxes were never looked at); discard it
  // (undo once on the way), submit.
  await a.keyboard.press("n");
  await a.waitForFunction((old) => document.body.dataset.ready === "true" &&
    (document.body.dataset.image !== old || Number(document.body.dataset.unseen) > 0), String(imageA), { timeout: 30000 });
  if (Number((await shown(a)).unseen) > 0) {
    expect((await review(imageA)).state === "held", "a warning about unseen boxes submits nothing");
    await a.keyboard.press("n");
  }
  await a.waitForFunction((old) => document.body.dataset.ready === "true" && document.body.dataset.image !== old,
    String(imageA), { timeout: 30000 });
  const imageA2 = Number((await shown(a)).image);
  expect((await review(imageA)).state === "done", `image ${imageA} is done after submit`);
  expect(imageA2 !== imageB, "the next image is not the one the other annotator holds");

  // Back to the image submitted, read only, while the one held stays A's; forward to it with
  // its lease; back again, and reopen the submitted image to correct it.
  const showing = (image, readOnly) => a.waitForFunction(([want, ro]) => document.body.dataset.ready === "true" &&
    document.body.dataset.image === want && document.body.dataset.readOnly === ro, [String(image), String(readOnly)],
    { timeout: 30000 });
  await a.keyboard.press("p");
  await showing(imageA, true);
  let heldA2 = await review(imageA2);
  expect(heldA2.state === "held" && heldA2.holder === "ann-a", `image ${imageA2} stays A's while A looks back`);
  await a.keyboard.press("n");
  await showing(imageA2, false);
  heldA2 = await review(imageA2);
  expect(heldA2.state === "held" && heldA2.holder === "ann-a", `n comes back to image ${imageA2}, still A's`);
  await a.keyboard.press("p");
  await showing(imageA, true);
  await a.keyboard.press("o");
  await showing(imageA, false);
  let reopened = await review(imageA);
  expect(reopened.state === "held" && reopened.holder === "ann-a", `image ${imageA} reopened by A: ${reopened.state}`);
  const corrected = Number((await shown(a)).selected);
  const beforeFix = await stored(imageA, corrected);
  await a.keyboard.press("d");
  await settled(a, reopened.version + 1);
  const afterFix = await stored(imageA, corrected);
  close(afterFix.box.center_cam[0], beforeFix.box.center_cam[0] + 0.05 * col(beforeFix.box.R_cam, 0)[0], 1e-12,
    "the reopened image takes a nudge");
  // Only one of its boxes was looked at since it was reopened: said, and nothing submitted.
  await a.keyboard.press("n");
  await a.waitForFunction(() => Number(document.body.dataset.unseen) > 0, null, { timeout: 20000 });
  expect((await a.textContent("#banner")).includes("never looked at"), "the page says which boxes were never looked at");
  expect((await review(imageA)).state === "held", "nothing is submitted on the warning");
  await a.keyboard.press("n");
  await showing(imageA2, false);
  expect((await review(imageA)).state === "done", `image ${imageA} is done again once submitted`);
  heldA2 = await review(imageA2);
  expect(heldA2.state === "held" && heldA2.holder === "ann-a", `submitting it comes back to image ${imageA2}`);
  finalA = await review(imageA);
  let v2 = (await review(imageA2)).version;
  await a.selectOption("#discard-reason", "no_valid_object");
  await a.click("#discard");
  await settled(a, ++v2);
  expect((await review(imageA2)).discarded === "no_valid_object", "the image is discarded with its reason");
  await a.evaluate(() => document.activeElement.blur());
  await a.keyboard.press("Control+z");
  await settled(a, ++v2);
  expect((await review(imageA2)).discarded === null, "undo takes the discard back");
  await a.click("#discard");
  await settled(a, ++v2);
  await a.screenshot({ path: `${artifacts}/review-discarded.png` });
  await a.keyboard.press("n");
  await a.waitForFunction((old) => ["true", "empty"].includes(document.body.dataset.ready) && document.body.dataset.image !== old,
    String(imageA2), { timeout: 30000 });
  expect((await review(imageA2)).state === "done", `image ${imageA2} is done`);

  // The refined export: the discarded image and the rejected box are out, the edited boxes
  // are the stored ones, each with its provenance.
  const exported = await api(`/v1/datasets/${dataset}/export?labels=refined`);
  const imageOf = new Map(exported.images.map((i) => [i.id, i.coco_image_id]));
  const byAnnotation = new Map(exported.annotations.map((x) => [x.coco_annotation_id, x]));
  expect(!exported.images.some((i) => i.coco_image_id === imageA2), "the discarded image is not exported");
  expect(!exported.annotations.some((x) => imageOf.get(x.image_id) === imageA2), "nor are its boxes");
  expect(!byAnnotation.has(second), "the rejected box is not exported");
  for (const id of [first, third]) {
    const x = byAnnotation.get(id);
    const want = finalA.boxes.find((y) => y.annotation_id === id).box;
    expect(x, `box ${id} is exported`);
    for (let i = 0; i < 3; i++) {
      close(x.center_cam[i], want.center_cam[i], 1e-9, `export ${id} centre ${i}`);
      close(x.dimensions[i], want.dimensions[i], 1e-9, `export ${id} dimension ${i}`);
    }
    expect(x.diagnostics.review.status === "refined" && x.diagnostics.review.annotator === "ann-a",
      `box ${id}'s provenance: ${JSON.stringify(x.diagnostics.review)}`);
  }
  const pseudoExport = await api(`/v1/datasets/${dataset}/export`);
  expect(pseudoExport.annotations.some((x) => x.coco_annotation_id === second), "the pseudo export keeps every box");
  await b.screenshot({ path: `${artifacts}/review-second-annotator.png` });
  if (problems.length) throw new Error("the page reported errors:\n" + problems.join("\n"));
  console.log(`review check passed: images ${imageA} (4 nudges, a rotation, a corner drag, reject/undo/redo, fit, accept; ` +
    `back, forward, reopened and corrected; ${imageA2} (discarded) by ann-a, ${imageB} held by ann-b; screenshots in ${artifacts}`);
} finally {
  await browser.close();
}
