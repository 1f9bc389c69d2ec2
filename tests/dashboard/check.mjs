// The dashboard in a real browser: every number on the page must equal the JSON API's,
// the gallery's overlays must load, and a click on a failure group's Retry button must
// put that group's jobs back in the queue. Saves a screenshot.
//   node check.mjs BASE_URL ADMIN_TOKEN SCREENSHOT.png
import { chromium } from "playwright-core";

const [base, token, screenshot] = process.argv.slice(2);
if (!screenshot) {
  console.error("usage: node check.mjs BASE_URL ADMIN_TOKEN SCREENSHOT.png");
  process.exit(2);
}

async function api(path, options = {}) {
  const headers = Object.assign({ Authorization: "Bearer " + token }, options.headers || {});
  const response = await fetch(base + path, Object.assign({}, options, { headers }));
  if (!response.ok) throw new Error(`${path}: HTTP ${response.status}`);
  return response.json();
}

function expect(condition, message) {
  if (!condition) throw new Error("dashboard check failed: " + message);
}

const sum = (o) => Object.values(o || {}).reduce((a, b) => a + b, 0);

const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
  ],
});
const problems = [];
try {
  const context = await browser.newContext({ viewport: { width: 1280, height: 1100 } });
  const page = await context.newPage();
  page.on("pageerror", (e) => problems.push("page error: " + e.message));
  page.on("console", (m) => { if (m.type() === "error") problems.push("console: " + m.text()); });
  await page.addInitScript((t) => localStorage.setItem("la3d-token", t), token);
  await page.goto(base + "/");
  await page.waitForSelector('body[data-ready="true"]', { timeout: 20000 });

  const list = await api("/v1/datasets");
  expect(list.datasets.length >= 2, "two datasets submitted");
  let withFailures = null;
  for (const d of list.datasets) {
    const sel = `[data-dataset="${d.id}"]`;
    const field = async (name) => (await page.textContent(`${sel} [data-field="${name}"]`)).trim();
    const shown = {
      state: await field("state"),
      boxes: await field("boxes"),
      selected: await field("selected"),
      objects_done: await field("objects_done"),
      skipped: await field("skipped"),
      failed: await field("failed"),
      no_box: await field("no_box"),
    };
    const json = {
      state: d.state,
      boxes: String(d.boxes),
      selected: String(d.selected),
      objects_done: String(d.objects_done),
      skipped: String(sum(d.skipped)),
      failed: String(sum(d.failed)),
      no_box: String(sum(d.no_box)),
    };
    expect(JSON.stringify(shown) === JSON.stringify(json),
      `dataset ${d.id}: page ${JSON.stringify(shown)} vs JSON ${JSON.stringify(json)}`);
    const width = await page.$eval(`${sel} .bar .fill`, (e) => parseFloat(e.style.width));
    const share = d.selected > 0 ? 100 * d.objects_done / d.selected : 0;
    expect(Math.abs(width - share) < 0.2, `dataset ${d.id}: bar ${width}% vs ${share}%`);
    for (const stage of Object.keys(d.stage_ms)) {
      const count = await page.textContent(`${sel} [data-stage="${stage}"] td:nth-child(2)`);
      expect(count.trim() === String(d.stage_ms[stage].count), `stage ${stage} count`);
    }
    const failures = await api(`/v1/datasets/${d.id}/failures`);
    for (const g of failures.groups) {
      const count = await page.textContent(`${sel} [data-failure="${g.code}"] .count`);
      expect(count.trim() === String(g.count), `failure group ${g.code}: ${count} vs ${g.count}`);
    }
    if (failures.groups.length && d.boxes > 0) withFailures = { d, failures };
  }
  expect(withFailures, "a finished dataset with dead jobs");
  const { d, failures } = withFailures;
  const sel = `[data-dataset="${d.id}"]`;

  // The gallery: the worst boxes' overlays, loaded, in the API's order.
  const worst = await api(`/v1/datasets/${d.id}/worst?limit=8`);
  await page.waitForFunction((s) => {
    const imgs = [...document.querySelectorAll(s + " .gallery img")];
    return imgs.length > 0 && imgs.every((i) => i.complete && i.naturalWidth > 0);
  }, sel, { timeout: 20000 });
  const shownIds = await page.$$eval(`${sel} .gallery img`, (imgs) => imgs.map((i) => Number(i.dataset.annotation)));
  expect(JSON.stringify(shownIds) === JSON.stringify(worst.boxes.map((b) => b.annotation_id)),
    `gallery ${shownIds} vs worst ${worst.boxes.map((b) => b.annotation_id)}`);
  const bars = await page.$$eval(`${sel} svg.throughput rect`, (rs) => rs.map((r) => Number(r.dataset.jobs)));
  const series = await api(`/v1/datasets/${d.id}/throughput?minutes=30`);
  expect(sum(bars) === sum(series.points.map((p) => p.jobs)) && sum(bars) > 0, "throughput bars");

  await page.screenshot({ path: screenshot, fullPage: true });

  // Retry one group from the page; the API must show its jobs queued again.
  const group = failures.groups[0];
  await page.click(`${sel} [data-failure="${group.code}"] button.retry`);
  let after = null;
  for (let i = 0; i < 100; i++) {
    after = await api(`/v1/datasets/${d.id}/failures`);
    if (!after.groups.some((g) => g.code === group.code)) break;
    await new Promise((r) => setTimeout(r, 100));
  }
  expect(!after.groups.some((g) => g.code === group.code), `group ${group.code} still dead after Retry`);
  const progress = await api(`/v1/datasets/${d.id}`);
  const queued = sum(progress.jobs.scene && { a: progress.jobs.scene.available || 0 }) +
    sum(progress.jobs.object && { a: progress.jobs.object.blocked || 0, b: progress.jobs.object.available || 0 });
  expect(queued >= group.count, `retried jobs queued: ${queued} < ${group.count}`);
  await page.waitForFunction(([s, code]) => !document.querySelector(`${s} [data-failure="${code}"]`),
    [sel, group.code], { timeout: 10000 });
  expect(problems.length === 0, problems.join("; "));
  console.log(`dashboard: ${list.datasets.length} datasets match the API, ${shownIds.length} overlays, ` +
    `retried ${group.count} jobs of ${group.code}; screenshot ${screenshot}`);
} finally {
  await browser.close();
}
