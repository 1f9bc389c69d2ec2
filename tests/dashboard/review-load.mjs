// The review page's load of a scene's point cloud, as the annotator waits for it: fetch,
// parse and upload to WebGL, timed by the page (body[data-points-ms]) over N page loads.
// Each load claims another image and submits it unchanged. Then EDITS key presses on one
// box, each timed by the page from the key press to the store's answer drawn
// (body[data-last-edit-ms]). Prints the figures; asserts nothing (scripts/bench-review).
//   node review-load.mjs BASE_URL TOKEN DATASET_ID N [EDITS]
import { chromium } from "playwright-core";

const [base, token, dataset, runs, editRuns] = process.argv.slice(2);
const n = Number(runs || 10);
const edits = Number(editRuns || 200);
const editTimes = [], storeTimes = [];
let editSize = "";
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: ["--headless", "--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader"],
});
const times = [];
let size = "";
try {
  for (let i = 0; i < n; i++) {
    const context = await browser.newContext({ viewport: { width: 1400, height: 900 } });
    const page = await context.newPage();
    await page.addInitScript((t) => localStorage.setItem("la3d-token", t), token);
    await page.goto(`${base}/review?dataset=${dataset}&annotator=load-${i}&order=image`);
    await page.waitForSelector('body[data-ready="true"]', { timeout: 30000 });
    const d = await page.evaluate(() => Object.assign({}, document.body.dataset));
    times.push(Number(d.pointsMs));
    size = `${d.points} points`;
    // Done with it, unchanged, so the next page claims the next image.
    await page.evaluate(async ([b, ds]) => {
      const lease = JSON.parse(sessionStorage.getItem("la3d-review-lease"));
      const r = await fetch(`${b}/v1/datasets/${ds}/review/images/${lease.image}`, {
        headers: { Authorization: "Bearer " + localStorage.getItem("la3d-token") },
      });
      const v = (await r.json()).version;
      await fetch(`${b}/v1/datasets/${ds}/review/images/${lease.image}/submit`, {
        method: "POST",
        headers: { "Content-Type": "application/json", Authorization: "Bearer " + localStorage.getItem("la3d-token") },
        body: JSON.stringify({ token: lease.token, version: v, time_ms: 0 }),
      });
    }, [base, dataset]);
    await context.close();
  }
  // Key presses on one box, one at a time: d and a along x, alternately.
  const context = await browser.newContext({ viewport: { width: 1400, height: 900 } });
  const page = await context.newPage();
  await page.addInitScript((t) => localStorage.setItem("la3d-token", t), token);
  await page.goto(`${base}/review?dataset=${dataset}&annotator=edits&order=image`);
  await page.waitForSelector('body[data-ready="true"]', { timeout: 30000 });
  editSize = `${await page.evaluate(() => document.body.dataset.points)} points`;
  for (let i = 0; i < edits; i++) {
    const before = Number(await page.evaluate(() => document.body.dataset.edits || 0));
    await page.keyboard.press(i % 2 ? "a" : "d");
    await page.waitForFunction((b) => Number(document.body.dataset.edits || 0) > b, before, { timeout: 20000 });
    const [all, store] = await page.evaluate(() => [document.body.dataset.lastEditMs, document.body.dataset.lastStoreMs]);
    editTimes.push(Number(all));
    storeTimes.push(Number(store));
  }
  await context.close();
} finally {
  await browser.close();
}
times.sort((a, b) => a - b);
const q = (p) => times[Math.min(times.length - 1, Math.round((times.length - 1) * p))];
console.log(`review page: point cloud in the page (${size}), ${times.length} loads`);
console.log(`  p50 ${q(0.5).toFixed(1)} ms   max ${q(1).toFixed(1)} ms   goal < 1000 ms: ${q(1) < 1000 ? "met" : "NOT met"}`);
editTimes.sort((a, b) => a - b);
storeTimes.sort((a, b) => a - b);
const at = (list, p) => list[Math.min(list.length - 1, Math.round((list.length - 1) * p))];
const e = (p) => at(editTimes, p);
console.log(`review page: key press to the store's answer drawn (${editSize}), ${editTimes.length} edits`);
console.log(`  p50 ${e(0.5).toFixed(1)} ms   p90 ${e(0.9).toFixed(1)} ms   p99 ${e(0.99).toFixed(1)} ms   max ${e(1).toFixed(1)} ms` +
  `   goal p99 < 50 ms: ${e(0.99) < 50 ? "met" : "NOT met"}`);
console.log(`  of which the request to the store's answer: p50 ${at(storeTimes, 0.5).toFixed(1)} ms   p99 ${at(storeTimes, 0.99).toFixed(1)} ms`);
