// Trestle viewer: a small single-page app over the public API. No build step, no CDN.
"use strict";

const KEY = "trestle.key";
const main = document.getElementById("main");
const crumbs = document.getElementById("crumbs");
const keyInput = document.getElementById("key");
let pollTimer = null;
const objectUrls = [];

function key() { return localStorage.getItem(KEY) || ""; }

class ApiError extends Error {
  constructor(status, body) {
    const e = (body && body.error) || {};
    super(`${status} ${e.code || ""}: ${e.message || "request failed"}`);
    this.status = status;
  }
}

async function api(path) {
  const r = await fetch(path, { headers: { Authorization: `Bearer ${key()}` } });
  const body = r.headers.get("content-type")?.includes("json") ? await r.json() : null;
  if (!r.ok) throw new ApiError(r.status, body);
  return body;
}

// Every page of a list endpoint.
async function all(path) {
  const items = [];
  for (let offset = 0; ; ) {
    const sep = path.includes("?") ? "&" : "?";
    const page = await api(`${path}${sep}limit=500&offset=${offset}`);
    items.push(...page.items);
    offset += page.items.length;
    if (page.items.length === 0 || offset >= page.total || items.length >= 10000) return items;
  }
}

// Pictures need the key too, so they are fetched and shown from a blob URL.
async function picture(img, path) {
  img.dataset.state = "loading";
  const r = await fetch(path, { headers: { Authorization: `Bearer ${key()}` } });
  if (!r.ok) {
    img.dataset.state = "failed";
    img.alt = `${r.status}: could not draw this picture`;
    return;
  }
  const url = URL.createObjectURL(await r.blob());
  objectUrls.push(url);
  img.onload = () => { img.dataset.state = "loaded"; };
  img.src = url;
}

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "onclick") e.onclick = v; else if (v !== undefined && v !== null) e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

function setCrumbs(...links) {
  crumbs.replaceChildren(...links.map(([text, href]) => el("a", { href }, text)));
}

function show(...nodes) { main.replaceChildren(...nodes); }

function fail(e) {
  if (e instanceof ApiError && e.status === 401) {
    show(el("p", { class: "error" }, "This key is not accepted: ", e.message), el("p", { class: "hint" }, "Paste another key above."));
  } else {
    show(el("p", { class: "error" }, e.message || String(e)));
  }
  document.body.dataset.view = "error";
}

// A table whose columns sort when their header is clicked.
function sortable(id, columns, rows, onRow, initial = 0) {
  let by = initial, asc = false;
  const table = el("table", { id });
  const head = el("tr");
  const body = el("tbody");
  const render = () => {
    const col = columns[by];
    const sorted = [...rows].sort((a, b) => {
      const x = col.value(a), y = col.value(b);
      const c = typeof x === "number" ? x - y : String(x).localeCompare(String(y));
      return asc ? c : -c;
    });
    head.querySelectorAll("th").forEach((th, i) => { th.className = i === by ? `sorted${asc ? " asc" : ""}` : ""; });
    body.replaceChildren(...sorted.map(r => {
      const tr = el("tr", { "data-id": r.id }, ...columns.map(c => el("td", {}, c.show ? c.show(r) : c.value(r))));
      tr.onclick = () => onRow(r);
      return tr;
    }));
  };
  columns.forEach((c, i) => {
    const th = el("th", {}, c.title);
    th.onclick = () => { if (by === i) asc = !asc; else { by = i; asc = false; } render(); };
    head.append(th);
  });
  table.append(el("thead", {}, head), body);
  render();
  return table;
}

function growth(chain) {
  const g = chain.growth || [];
  if (g.length < 2) return 0;
  return g[g.length - 1].length_px - g[0].length_px;
}

async function assetsPage() {
  setCrumbs(["Assets", "#/"]);
  const assets = await all("/v1/assets");
  show(
    el("h1", {}, "Assets"),
    assets.length === 0 ? el("p", { class: "hint" }, "No assets yet: create one through the API or run the demo.") :
      sortable("assets", [
        { title: "id", value: a => a.id },
        { title: "name", value: a => a.name, show: a => el("a", { class: "asset-link", href: `#/assets/${a.id}` }, a.name) },
        { title: "created", value: a => a.created_at },
      ], assets, a => { location.hash = `#/assets/${a.id}`; }),
  );
  document.body.dataset.view = "assets";
}

async function assetPage(id) {
  const [asset, progress, chains] = await Promise.all([
    api(`/v1/assets/${id}`), api(`/v1/assets/${id}/progress`), all(`/v1/assets/${id}/chains`),
  ]);
  setCrumbs(["Assets", "#/"], [asset.name, `#/assets/${id}`]);
  const p = progress;
  const status = el("div", { class: "progress", id: "progress" },
    ...["images_total", "ingested", "indexed", "matched", "failed", "tasks_pending"].map(k =>
      el("span", {}, `${k.replace("_", " ")}: `, el("b", {}, p[k]))),
    el("span", { class: p.chains_up_to_date ? "" : "pending" }, p.chains_up_to_date ? "results up to date" : "still processing…"));
  const table = sortable("chains", [
    { title: "chain", value: c => c.id },
    { title: "class", value: c => c.class },
    { title: "photos", value: c => c.images },
    { title: "occurrences", value: c => c.size },
    { title: "surveys", value: c => c.survey_ids.length },
    { title: "first seen", value: c => c.first_seen },
    { title: "last seen", value: c => c.last_seen },
    { title: "length px (largest)", value: c => Math.max(0, ...c.growth.map(g => g.length_px)), show: c => Math.round(Math.max(0, ...c.growth.map(g => g.length_px))) },
    { title: "growth px", value: growth, show: c => { const g = growth(c); return g ? el("span", { class: g > 0 ? "grow" : "" }, `${g > 0 ? "+" : ""}${Math.round(g)}`) : "–"; } },
  ], chains, c => { location.hash = `#/chains/${c.id}`; }, 3);
  show(el("h1", {}, asset.name), status,
    el("h2", {}, `${chains.length} defect${chains.length === 1 ? "" : "s"}`),
    chains.length ? table : el("p", { class: "hint" }, "No chains yet."));
  document.body.dataset.view = "asset";
  if (!p.chains_up_to_date) pollTimer = setTimeout(route, 3000);
}

async function chainPage(id) {
  const chain = await api(`/v1/chains/${id}`);
  const asset = await api(`/v1/assets/${chain.asset_id}`);
  setCrumbs(["Assets", "#/"], [asset.name, `#/assets/${asset.id}`], [`chain ${id}`, `#/chains/${id}`]);
  const view = el("img", { id: "chain-view", class: "picture", alt: `chain ${id}` });
  const occ = chain.occurrences || [];
  const rows = occ.map(o => el("tr", {},
    el("td", {}, o.captured_on),
    el("td", {}, el("a", { class: "image-link", href: `#/images/${o.image_id}` }, o.file_name)),
    el("td", {}, o.detection.id),
    el("td", {}, o.detection.bbox.join(", ")),
    el("td", {}, o.detection.area),
    el("td", {}, Math.round(o.detection.length_px))));
  show(
    el("h1", {}, `Chain ${id}: ${chain.class}`),
    el("p", {}, `${chain.size} occurrences in ${chain.images} photos, ${chain.survey_ids.length} survey(s), seen ${chain.first_seen} to ${chain.last_seen}.`),
    view,
    el("h2", {}, "Occurrences"),
    el("table", { id: "occurrences" },
      el("thead", {}, el("tr", {}, ...["survey date", "photo", "detection", "bbox", "area px", "length px"].map(t => el("th", {}, t)))),
      el("tbody", {}, ...rows)),
  );
  document.body.dataset.view = "chain";
  await picture(view, `/v1/chains/${id}/view.png`);
}

async function imagePage(id) {
  const image = await api(`/v1/images/${id}`);
  const [asset, dets] = await Promise.all([api(`/v1/assets/${image.asset_id}`), api(`/v1/images/${id}/detections`)]);
  setCrumbs(["Assets", "#/"], [asset.name, `#/assets/${asset.id}`], [image.file_name, `#/images/${id}`]);
  const overlay = el("img", { id: "overlay", class: "picture", alt: image.file_name });
  const rows = dets.items.map(d => el("tr", {},
    el("td", {}, d.id), el("td", {}, d.class), el("td", {}, d.score ?? "–"),
    el("td", {}, d.chain_id ? el("a", { href: `#/chains/${d.chain_id}` }, `chain ${d.chain_id}`) : "–"),
    el("td", {}, d.area), el("td", {}, Math.round(d.length_px))));
  show(
    el("h1", {}, image.file_name),
    el("p", {}, `${image.width}×${image.height}, survey ${image.survey_id}${image.exif?.captured_at ? `, taken ${image.exif.captured_at}` : ""}.`),
    overlay,
    el("h2", {}, "Detections"),
    el("table", { id: "detections" },
      el("thead", {}, el("tr", {}, ...["id", "class", "score", "chain", "area px", "length px"].map(t => el("th", {}, t)))),
      el("tbody", {}, ...rows)),
  );
  document.body.dataset.view = "image";
  await picture(overlay, `/v1/images/${id}/overlay.jpg?width=${Math.min(1600, image.width)}`);
}

async function route() {
  clearTimeout(pollTimer);
  while (objectUrls.length) URL.revokeObjectURL(objectUrls.pop());
  document.body.dataset.view = "loading";
  if (!key()) { show(el("p", { class: "hint" }, "Paste an API key above to begin.")); document.body.dataset.view = "nokey"; return; }
  const parts = location.hash.replace(/^#\/?/, "").split("/");
  try {
    if (parts[0] === "assets" && parts[1]) await assetPage(Number(parts[1]));
    else if (parts[0] === "chains" && parts[1]) await chainPage(Number(parts[1]));
    else if (parts[0] === "images" && parts[1]) await imagePage(Number(parts[1]));
    else await assetsPage();
  } catch (e) { fail(e); }
}

document.getElementById("key-form").onsubmit = ev => {
  ev.preventDefault();
  if (keyInput.value.trim()) localStorage.setItem(KEY, keyInput.value.trim());
  keyInput.value = "";
  route();
};
document.getElementById("forget-key").onclick = () => { localStorage.removeItem(KEY); route(); };
window.addEventListener("hashchange", route);
route();
