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

function largest(chain) {
  const mm = chain.growth.filter(g => g.length_mm != null).map(g => g.length_mm);
  if (mm.length) return { v: Math.max(...mm), unit: "mm" };
  return { v: Math.max(0, ...chain.growth.map(g => g.length_px)), unit: "px" };
}

// Growth from the first survey to the last, in mm where both have a scale, else px.
function growth(chain) {
  const g = chain.growth || [];
  if (g.length < 2) return { v: 0, unit: "" };
  const [a, b] = [g[0], g[g.length - 1]];
  if (a.length_mm != null && b.length_mm != null) return { v: b.length_mm - a.length_mm, unit: "mm" };
  return { v: b.length_px - a.length_px, unit: "px" };
}

// Pictures fetched only once they scroll into view (a survey may hold hundreds of photos).
const lazy = new IntersectionObserver(entries => {
  for (const e of entries) {
    if (!e.isIntersecting) continue;
    lazy.unobserve(e.target);
    picture(e.target, e.target.dataset.src);
  }
}, { rootMargin: "300px" });

function lazyPicture(path, attrs) {
  const img = el("img", { ...attrs, "data-src": path, "data-state": "waiting" });
  lazy.observe(img);
  return img;
}

// Where the photos were taken: an SVG of their GPS positions (no map tiles), the photos of
// `highlight` (image ids) drawn larger and in the accent colour. Null when no photo has GPS.
function gpsPlot(images, highlight = new Set()) {
  const located = images.filter(i => i.exif && i.exif.gps);
  if (!located.length) return null;
  const lat = located.map(i => i.exif.gps.lat), lon = located.map(i => i.exif.gps.lon);
  const k = Math.cos((Math.min(...lat) + Math.max(...lat)) / 2 * Math.PI / 180);
  const xs = lon.map(v => v * k), ys = lat;
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const W = 520, H = 360, pad = 16, band = 18;
  const [sx, sy] = [Math.max(x1 - x0, 1e-9), Math.max(y1 - y0, 1e-9)];
  const s = Math.min((W - 2 * pad) / sx, (H - 2 * pad - band) / sy);
  // Centred, north up, one scale on both axes.
  const px = x => pad + (W - 2 * pad - sx * s) / 2 + (x - x0) * s;
  const py = y => pad + (H - 2 * pad - band - sy * s) / 2 + (y1 - y) * s;
  const ns = "http://www.w3.org/2000/svg";
  const svg = document.createElementNS(ns, "svg");
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  svg.setAttribute("id", "gps-plot");
  svg.setAttribute("class", "gps");
  const metres = Math.max(sx, sy) * 111320;
  const note = document.createElementNS(ns, "text");
  note.setAttribute("x", pad); note.setAttribute("y", H - 6);
  note.textContent = `${located.length} of ${images.length} photos with GPS; north up; the plot spans ${metres < 1000 ? metres.toFixed(metres < 10 ? 1 : 0) + " m" : (metres / 1000).toFixed(1) + " km"}`;
  svg.append(note);
  const order = located.map((_, i) => i).sort((a, b) => highlight.has(located[a].id) - highlight.has(located[b].id));
  for (const i of order) {
    const c = document.createElementNS(ns, "circle");
    const on = highlight.has(located[i].id);
    c.setAttribute("cx", px(xs[i]).toFixed(1));
    c.setAttribute("cy", py(ys[i]).toFixed(1));
    c.setAttribute("r", on ? 6 : 3.5);
    c.setAttribute("class", on ? "on" : "");
    c.setAttribute("data-image", located[i].id);
    const t = document.createElementNS(ns, "title");
    t.textContent = located[i].file_name;
    c.append(t);
    svg.append(c);
  }
  return svg;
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

async function assetImages(id) {
  const surveys = await all(`/v1/assets/${id}/surveys`);
  surveys.sort((a, b) => String(a.captured_on).localeCompare(String(b.captured_on)) || a.id - b.id);
  const photos = await Promise.all(surveys.map(s => all(`/v1/surveys/${s.id}/images`)));
  return surveys.map((s, i) => ({ survey: s, images: photos[i] }));
}

function photoGrid(survey, images) {
  return el("section", { class: "survey", "data-survey": survey.id },
    el("h3", {}, `${survey.captured_on} · ${survey.name} · ${images.length} photo${images.length === 1 ? "" : "s"}`),
    el("div", { class: "grid" }, ...images.map(i => el("a", { class: "tile", href: `#/images/${i.id}`, title: i.file_name },
      lazyPicture(`/v1/images/${i.id}/thumbnail`, { alt: i.file_name }),
      el("span", { class: `count${i.defects ? " some" : ""}`, "data-defects": i.defects ?? 0 }, `${i.defects ?? 0}`)))));
}

async function assetPage(id) {
  const [asset, progress, chains, bySurvey] = await Promise.all([
    api(`/v1/assets/${id}`), api(`/v1/assets/${id}/progress`), all(`/v1/assets/${id}/chains`), assetImages(id),
  ]);
  setCrumbs(["Assets", "#/"], [asset.name, `#/assets/${id}`]);
  const p = progress;
  const status = el("div", { class: "progress", id: "progress" },
    ...["images_total", "ingested", "indexed", "matched", "failed", "tasks_pending"].map(k =>
      el("span", {}, `${k.replace("_", " ")}: `, el("b", {}, p[k]))),
    el("span", { class: p.chains_up_to_date ? "" : "pending" }, p.chains_up_to_date ? "results up to date" : "still processing…"));
  const columns = [
    { title: "", value: c => c.id, show: c => lazyPicture(`/v1/chains/${c.id}/thumbnail.jpg?width=96`, { class: "thumb", alt: `chain ${c.id}` }) },
    { title: "chain", value: c => c.id },
    { title: "class", value: c => c.class },
    { title: "photos", value: c => c.images },
    { title: "occurrences", value: c => c.size },
    { title: "surveys", value: c => c.survey_ids.length },
    { title: "first seen", value: c => c.first_seen },
    { title: "last seen", value: c => c.last_seen },
    // mm sorts above px: a measured size outranks an unmeasured one.
    { title: "length (largest)", value: c => { const l = largest(c); return (l.unit === "mm" ? 1e9 : 0) + l.v; }, show: c => { const l = largest(c); return `${l.unit === "mm" ? l.v.toFixed(0) : Math.round(l.v)} ${l.unit}`; } },
    { title: "growth", value: c => growth(c).v, show: c => { const g = growth(c); return g.v ? el("span", { class: g.v > 0 ? "grow" : "" }, `${g.v > 0 ? "+" : ""}${Math.round(g.v)} ${g.unit}`) : "–"; } },
  ];
  const classes = [...new Set(chains.map(c => c.class))].sort();
  const classFilter = el("select", { id: "filter-class" }, el("option", { value: "" }, "every class"), ...classes.map(c => el("option", { value: c }, c)));
  const surveyFilter = el("select", { id: "filter-survey" }, el("option", { value: "" }, "every survey"),
    ...bySurvey.map(({ survey }) => el("option", { value: survey.id }, `${survey.captured_on} ${survey.name}`)));
  const holder = el("div", { id: "chains-holder" });
  const heading = el("h2", {});
  const draw = () => {
    const cls = classFilter.value, sv = Number(surveyFilter.value);
    const rows = chains.filter(c => (!cls || c.class === cls) && (!sv || c.survey_ids.includes(sv)));
    heading.textContent = `${rows.length} defect${rows.length === 1 ? "" : "s"}${rows.length < chains.length ? ` of ${chains.length}` : ""}`;
    holder.replaceChildren(rows.length ? sortable("chains", columns, rows, c => { location.hash = `#/chains/${c.id}`; }, 4)
      : el("p", { class: "hint" }, chains.length ? "No chain matches the filter." : "No chains yet."));
  };
  classFilter.onchange = draw;
  surveyFilter.onchange = draw;
  draw();
  const everyImage = bySurvey.flatMap(s => s.images);
  const plot = gpsPlot(everyImage);
  show(el("h1", {}, asset.name), status,
    heading, el("div", { class: "filters" }, el("label", {}, "Class ", classFilter), el("label", {}, "Survey ", surveyFilter)),
    holder,
    ...(plot ? [el("h2", {}, "Where the photos were taken"), plot] : []),
    el("h2", {}, "Photos by survey"),
    el("p", { class: "hint" }, "The number on each photo counts its defects."),
    ...bySurvey.map(({ survey, images }) => photoGrid(survey, images)));
  document.body.dataset.view = "asset";
  if (!p.chains_up_to_date) pollTimer = setTimeout(route, 3000);
}

async function chainPage(id) {
  const chain = await api(`/v1/chains/${id}`);
  const [asset, bySurvey] = await Promise.all([api(`/v1/assets/${chain.asset_id}`), assetImages(chain.asset_id)]);
  setCrumbs(["Assets", "#/"], [asset.name, `#/assets/${asset.id}`], [`chain ${id}`, `#/chains/${id}`]);
  const view = el("img", { id: "chain-view", class: "picture", alt: `chain ${id}` });
  const occ = chain.occurrences || [];
  const rows = occ.map(o => el("tr", {},
    el("td", {}, o.captured_on),
    el("td", {}, el("a", { class: "image-link", href: `#/images/${o.image_id}` }, o.file_name)),
    el("td", {}, o.detection.id),
    el("td", {}, o.detection.bbox.join(", ")),
    el("td", {}, o.detection.area),
    el("td", {}, Math.round(o.detection.length_px)),
    el("td", {}, o.detection.length_mm != null ? o.detection.length_mm.toFixed(0) : "–")));
  const plot = gpsPlot(bySurvey.flatMap(s => s.images), new Set(occ.map(o => o.image_id)));
  show(
    el("h1", {}, `Chain ${id}: ${chain.class}`),
    el("p", {}, `${chain.size} occurrences in ${chain.images} photos, ${chain.survey_ids.length} survey(s), seen ${chain.first_seen} to ${chain.last_seen}.`),
    view,
    el("h2", {}, "Occurrences"),
    el("table", { id: "occurrences" },
      el("thead", {}, el("tr", {}, ...["survey date", "photo", "detection", "bbox", "area px", "length px", "length mm"].map(t => el("th", {}, t)))),
      el("tbody", {}, ...rows)),
    ...(plot ? [el("h2", {}, "Where its photos were taken"), plot] : []),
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
    el("td", {}, d.id), el("td", {}, d.class), el("td", {}, d.score != null ? d.score.toFixed(2) : "–"),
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
