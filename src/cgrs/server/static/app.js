// The cgrs search page: one request per (query, k, filters) to /api/search; the alpha slider and the
// coarse/reranked toggle re-sort the returned candidates here, with the same fusion as the server
// (cgrs.fusion.fuse, float32 arithmetic emulated with Math.fround), so stage 1 never runs again.
// Every piece of user or model text is put in the page with textContent, never as HTML.
"use strict";

const $ = (id) => document.getElementById(id);
const f32 = Math.fround;
const FILTERS = ["min_score", "folder", "near", "within", "bbox", "after", "before", "platform", "dedupe"];
const SVG = "http://www.w3.org/2000/svg";

const state = {
  defaults: null,    // /api/health
  answer: null,      // the last /api/search response
  order: "reranked", // or "coarse"
  alpha: 0.3,
  like: null,        // the example image's id ("more like this")
  shown: [],         // the hits as displayed (current order and alpha): what the exports write
};

// ---- fusion (mirrors cgrs.fusion) --------------------------------------------------------------
function normalize(values, how) {
  const v = values.map(f32);
  if (how === "none" || v.length === 0) return v;
  if (how === "minmax") {
    const lo = Math.min(...v), hi = Math.max(...v), span = f32(hi - lo);
    return v.map((x) => (span > 0 ? f32(f32(x - lo) / span) : 0));
  }
  if (how === "zscore") {
    const mean = f32(v.reduce((a, b) => a + b, 0) / v.length);
    const std = f32(Math.sqrt(v.reduce((a, b) => a + (b - mean) * (b - mean), 0) / v.length));
    return v.map((x) => (std > 0 ? f32(f32(x - mean) / std) : 0));
  }
  throw new Error("unknown normalization " + how);
}

// Hits sorted for the current order and alpha, each with the score it is sorted by. The hits with a
// final score (the pipeline's top_k) are re-ranked; those beyond (final_score null) keep the coarse order.
// An answer without a fusion block (filters, an example image) is shown in the server's order.
function ranked(answer, order, alpha) {
  const hits = answer.hits.slice().sort((a, b) => a.coarse_rank - b.coarse_rank);
  if (order === "coarse") {
    return hits.map((h, i) => ({ ...h, rank: i + 1, shown: h.coarse_score }));
  }
  const fusion = answer.fusion;
  if (!fusion) return answer.hits.map((h, i) => ({ ...h, rank: i + 1, shown: h.final_score }));
  const reranked = hits.filter((h) => h.final_score !== null).length;
  const head = hits.slice(0, reranked), tail = hits.slice(reranked);
  const coarse = normalize(head.map((h) => h[fusion.coarse_input]), fusion.normalization);
  const sem = normalize(head.map((h) => (h.caption_score === null ? fusion.missing_caption_score : h.caption_score)),
                        fusion.normalization);
  const a = f32(alpha), b = f32(1 - alpha);
  const scored = head.map((h, i) => ({ ...h, shown: f32(f32(a * coarse[i]) + f32(b * sem[i])) }));
  scored.sort((x, y) => (y.shown - x.shown) || (x.coarse_rank - y.coarse_rank)); // ties keep the coarse order
  return [...scored, ...tail.map((h) => ({ ...h, shown: null }))].map((h, i) => ({ ...h, rank: i + 1 }));
}

// ---- words -------------------------------------------------------------------------------------
const fmt = (x) => (x === null || x === undefined ? "–" : x.toFixed(3));

function alphaEffect(a) {
  if (a === 1) return "captions do not change the order";
  if (a === 0) return "only the captions decide the order";
  return `the image match weighs ${+a.toFixed(2)}, the caption match ${+(1 - a).toFixed(2)}`;
}

function alphaNote() {
  const d = state.defaults;
  if (!d) return "";
  if (state.order === "coarse") return "stage-1 order: the captions are not used";
  if (state.alpha === d.alpha) return d.alpha_note;
  return `alpha ${+state.alpha.toFixed(2)} (set on this page: ${alphaEffect(state.alpha)}); the default is ${d.alpha_note}`;
}

const NORMALISATION_WORDS = {
  none: "the image-match and caption-match scores are added as they are (both are cosine similarities, no rescaling)",
  minmax: "each score is rescaled to 0..1 over the candidates before the two are added",
  zscore: "each score is standardised (mean 0, spread 1) over the candidates before the two are added",
  auto: "the two scores are added as they are, or rescaled to 0..1 first when a rescorer scores the images",
};

function footer(normalization) {
  const h = state.defaults;
  if (!h) return;
  $("foot").textContent = `${h.images} images · images found by ${h.encoder}` + (h.rescorer ? `, rescored by ${h.rescorer}` : "") +
    ` · captions by ${h.captioner}, compared with the query by ${h.text_encoder}` +
    ` · the best ${h.top_k} are re-ranked by their captions: ${NORMALISATION_WORDS[normalization] || normalization}`;
}

// ---- rendering ------------------------------------------------------------------------------------
function el(tag, className, text) {
  const node = document.createElement(tag);
  if (className) node.className = className;
  if (text !== undefined) node.textContent = text;
  return node;
}

function captionLines(caption) {
  return (caption || "").split("\n").map((line) => line.trim()).filter(Boolean);
}

function scoreRows(hit, order) {
  const rows = order === "coarse"
    ? [["coarse", hit.coarse_score], ["caption", hit.caption_score], ["stage-1 rank", hit.coarse_rank]]
    : [["final", hit.shown], ["coarse", hit.coarse_score], ["caption", hit.caption_score]];
  if (hit.rescore !== null && hit.rescore !== undefined) rows.splice(2, 0, ["rescore", hit.rescore]);
  return rows;
}

function metaRows(hit) {
  const rows = [];
  if (hit.lat !== null && hit.lat !== undefined) rows.push(["place", `${hit.lat.toFixed(5)}, ${hit.lon.toFixed(5)}`]);
  if (hit.taken_at) rows.push(["taken", String(hit.taken_at).replace("T", " ")]);
  if (hit.platform) rows.push(["platform", hit.platform]);
  return rows;
}

function fillList(dl, rows) {
  dl.replaceChildren();
  for (const [name, value] of rows) {
    const dd = el("dd", "score-" + name.replace(/[^a-z]/g, ""));
    dd.textContent = typeof value === "string" ? value : Number.isInteger(value) ? String(value) : fmt(value);
    dl.append(el("dt", "", name), dd);
  }
}

function card(hit, order) {
  const node = el("article", "card");
  node.dataset.imageId = hit.image_id;
  node.dataset.rank = hit.rank;
  node.dataset.score = hit.shown;
  node.tabIndex = 0;

  const fig = el("div", "thumb");
  const img = el("img");
  img.src = hit.image_url + "?size=320";
  img.alt = captionLines(hit.caption)[0] || hit.image_id;
  img.decoding = "async";
  fig.append(img, el("span", "rank", "#" + hit.rank));
  if (order === "reranked" && hit.coarse_rank !== hit.rank) {
    const up = hit.coarse_rank > hit.rank;
    const move = el("span", "move " + (up ? "up" : "down"), (up ? "▲" : "▼") + Math.abs(hit.coarse_rank - hit.rank));
    move.title = "stage-1 rank " + hit.coarse_rank;
    fig.append(move);
  }

  const body = el("div", "body");
  const caption = el("div", "caption");
  const lines = captionLines(hit.caption);
  if (!lines.length) {
    caption.textContent = "(no caption)";
    caption.classList.add("missing");
  }
  // a multi-line caption (several descriptions, best first): the first one prominent
  lines.forEach((line, i) => caption.append(el("span", i === 0 ? "line first" : "line", line)));
  const scores = el("dl", "scores");
  fillList(scores, [...scoreRows(hit, order), ...metaRows(hit)]);
  const like = el("button", "like", "More like this");
  like.type = "button";
  like.addEventListener("click", (ev) => { ev.stopPropagation(); searchLike(hit.image_id); });
  body.append(el("h2", "image-id", hit.image_id), caption, scores, like);
  node.append(fig, body);
  node.addEventListener("click", () => openPreview(hit));
  node.addEventListener("keydown", (ev) => { if (ev.key === "Enter") openPreview(hit); });
  return node;
}

function openPreview(hit) {
  $("preview-img").src = hit.image_url;
  $("preview-img").alt = captionLines(hit.caption)[0] || hit.image_id;
  $("preview-name").textContent = hit.file_name;
  $("preview-id").textContent = "id " + hit.image_id;
  const lines = captionLines(hit.caption);
  $("preview-captions").replaceChildren(...(lines.length ? lines : ["(no caption)"]).map((line) => el("li", "", line)));
  const rows = [["rank", hit.rank], ["score", hit.shown], ["coarse", hit.coarse_score], ["caption", hit.caption_score],
    ["rescore", hit.rescore], ["stage-1 rank", hit.coarse_rank], [`final at α ${state.answer.alpha}`, hit.final_score],
    ["final rank", hit.final_rank]];
  fillList($("preview-scores"), rows.filter(([name, v]) => v !== undefined && !(name === "rescore" && v === null)));
  fillList($("preview-meta"), metaRows(hit));
  $("preview").dataset.imageId = hit.image_id;
  if (!$("preview").open) $("preview").showModal();
}

// Where the hits with coordinates lie: an equirectangular scatter drawn from the answer (no tiles).
function plot(hits) {
  const placed = hits.filter((h) => Number.isFinite(h.lat) && Number.isFinite(h.lon));
  $("plot-box").hidden = placed.length === 0;
  const svg = $("plot");
  svg.replaceChildren();
  if (!placed.length) return;
  const W = 360, H = 200, pad = 14;
  const lats = placed.map((h) => h.lat), lons = placed.map((h) => h.lon);
  const lo = [Math.min(...lons), Math.min(...lats)], hi = [Math.max(...lons), Math.max(...lats)];
  const span = Math.max(hi[0] - lo[0], hi[1] - lo[1], 1e-4);
  const scale = Math.min((W - 2 * pad) / span, (H - 2 * pad) / span);
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  const frame = document.createElementNS(SVG, "rect");
  Object.entries({ x: 1, y: 1, width: W - 2, height: H - 2, class: "frame" }).forEach(([k, v]) => frame.setAttribute(k, v));
  svg.append(frame);
  for (const h of placed) {
    const dot = document.createElementNS(SVG, "circle");
    dot.setAttribute("cx", (W / 2 + (h.lon - (lo[0] + hi[0]) / 2) * scale).toFixed(2));
    dot.setAttribute("cy", (H / 2 - (h.lat - (lo[1] + hi[1]) / 2) * scale).toFixed(2));
    dot.setAttribute("r", h.rank <= 3 ? 6 : 4);
    dot.setAttribute("class", "dot");
    dot.dataset.imageId = h.image_id;
    const title = document.createElementNS(SVG, "title");
    title.textContent = `#${h.rank} ${h.image_id}`;
    dot.append(title);
    dot.addEventListener("click", () => openPreview(h));
    svg.append(dot);
  }
  $("plot-caption").textContent = `${placed.length} of ${hits.length} results have a place: latitude ` +
    `${lo[1].toFixed(4)} to ${hi[1].toFixed(4)}, longitude ${lo[0].toFixed(4)} to ${hi[0].toFixed(4)}`;
}

function render() {
  const grid = $("grid");
  const answer = state.answer;
  $("alpha-box").classList.toggle("off", state.order === "coarse");
  $("alpha-note").textContent = alphaNote();
  $("export-json").disabled = $("export-csv").disabled = !answer;
  $("more").hidden = !answer || !state.defaults || answer.hits.length < answer.k || answer.k >= state.defaults.max_k;
  if (!answer) {
    state.shown = [];
    plot([]);
    if (!$("message").hidden) return grid.replaceChildren(); // the error says what to do
    grid.replaceChildren(el("p", "empty", "Describe a scene (objects, layout, what is next to what) and press Enter. " +
      "Stage 1 finds candidates by image-text similarity; their captions then re-rank them."));
    return;
  }
  const hits = state.shown = ranked(answer, state.order, state.alpha);
  grid.replaceChildren(...hits.map((h) => card(h, state.order)));
  grid.dataset.order = state.order;
  grid.dataset.alpha = String(state.alpha);
  plot(hits);
  footer(answer.fusion ? answer.fusion.normalization : state.defaults && state.defaults.normalization);
  const t = answer.timings_ms || {};
  const what = answer.like ? (answer.query ? `“${answer.query}” and images like ${answer.like}` : `images like ${answer.like}`)
    : `“${answer.query}”`;
  const how = state.order === "coarse" ? "stage-1 order" : `reranked, α = ${state.alpha.toFixed(2)}`;
  const took = answer.cached ? "answer from the cache" : `answered in ${Math.round(t.total || 0)} ms`;
  const hidden = answer.hidden ? ` · ${answer.hidden} near-duplicates hidden` : "";
  $("status").textContent = `${hits.length} results for ${what} · ${how} · ${took}${hidden}`;
}

function showMessage(text) {
  const box = $("message");
  box.textContent = text || "";
  box.hidden = !text;
}

// ---- the address bar: a search can be shared and reloaded ----------------------------------------
function filterValues() {
  const out = {};
  for (const name of FILTERS) {
    const value = $(name).value.trim();
    if (value) out[name] = value;
  }
  $("filter-count").textContent = Object.keys(out).length ? `(${Object.keys(out).length} set)` : "";
  return out;
}

function requestParams() {
  const params = new URLSearchParams();
  const q = $("q").value.trim();
  if (q) params.set("q", q);
  if (state.like) params.set("like", state.like);
  params.set("k", String(parseInt($("k").value, 10) || state.defaults?.k || 20));
  params.set("alpha", String(state.alpha));
  for (const [name, value] of Object.entries(filterValues())) params.set(name, value);
  return params;
}

function saveUrl() {
  const params = requestParams();
  if (state.defaults && params.get("alpha") === String(state.defaults.alpha)) params.delete("alpha");
  if (state.defaults && params.get("k") === String(state.defaults.k)) params.delete("k");
  if (state.order === "coarse") params.set("order", "coarse");
  history.replaceState(null, "", params.toString() ? "?" + params : location.pathname);
}

function loadUrl() {
  const params = new URL(location.href).searchParams;
  $("q").value = params.get("q") || "";
  state.like = params.get("like");
  if (params.has("k")) $("k").value = params.get("k");
  if (params.has("alpha") && params.get("alpha") !== "" && Number.isFinite(Number(params.get("alpha")))) setAlpha(params.get("alpha"));
  if (params.get("order") === "coarse") { state.order = "coarse"; $("order-coarse").checked = true; }
  for (const name of FILTERS) if (params.has(name)) $(name).value = params.get(name);
  if (Object.keys(filterValues()).length) $("filters").open = true;
  return Boolean($("q").value.trim() || state.like);
}

// ---- requests -------------------------------------------------------------------------------------
async function search() {
  const params = requestParams();
  $("status").textContent = "searching…";
  $("like-chip").hidden = !state.like;
  $("like-text").textContent = state.like ? "like " + state.like : "";
  showMessage("");
  saveUrl();
  document.body.classList.add("busy");
  try {
    const response = await fetch("/api/search?" + params);
    const body = await response.json();
    if (!response.ok) {
      state.answer = null;
      showMessage(body.message || `error ${response.status}`);
      render();
      $("status").textContent = "";
      return;
    }
    state.answer = body;
    render();
  } catch (err) {
    showMessage("the server did not answer: " + err);
    $("status").textContent = "";
  } finally {
    document.body.classList.remove("busy");
    document.body.dataset.searches = String(Number(document.body.dataset.searches || 0) + 1);
  }
}

function searchLike(imageId) {
  state.like = imageId;
  $("q").value = "";
  if ($("preview").open) $("preview").close();
  search();
}

function setAlpha(value) {
  state.alpha = Math.min(1, Math.max(0, Number(value)));
  $("alpha").value = String(state.alpha);
  $("alpha-value").textContent = state.alpha.toFixed(2);
}

// ---- exports (client side, from the answer as displayed) -------------------------------------------
const COLUMNS = ["rank", "image_id", "file_name", "image_url", "shown", "final_score", "coarse_score", "caption_score",
  "rescore", "coarse_rank", "final_rank", "lat", "lon", "taken_at", "platform", "caption"];

// One CSV cell: quoted, quotes doubled; text that a spreadsheet would run as a formula gets a leading '.
function csvCell(value) {
  if (value === null || value === undefined) return "";
  let text = String(value);
  if (typeof value === "string" && /^[=+\-@\t\r]/.test(text)) text = "'" + text;
  return '"' + text.replace(/"/g, '""') + '"';
}

function download(name, type, text) {
  const link = el("a");
  link.href = URL.createObjectURL(new Blob([text], { type }));
  link.download = name;
  document.body.append(link);
  link.click();
  link.remove();
  setTimeout(() => URL.revokeObjectURL(link.href), 1000);
}

function exportJson() {
  const a = state.answer;
  const doc = { query: a.query, like: a.like, k: a.k, order: state.order, alpha: state.alpha, filters: filterValues(),
    fusion: a.fusion, hits: state.shown.map((h) => Object.fromEntries(COLUMNS.map((c) => [c, h[c] ?? null]))) };
  download("cgrs-results.json", "application/json", JSON.stringify(doc, null, 1));
}

function exportCsv() {
  const rows = [COLUMNS.join(","), ...state.shown.map((h) => COLUMNS.map((c) => csvCell(h[c])).join(","))];
  download("cgrs-results.csv", "text/csv", rows.join("\r\n") + "\r\n");
}

// ---- start ------------------------------------------------------------------------------------------
async function init() {
  try {
    const health = await (await fetch("/api/health")).json();
    state.defaults = health;
    setAlpha(health.alpha);
    $("k").value = health.k;
    $("k").max = health.max_k;
    $("q").maxLength = health.max_query_chars;
    footer(health.normalization);
  } catch (err) {
    showMessage("cannot reach the server: " + err);
  }
  const searchable = () => $("q").value.trim() || state.like;
  $("search-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    if ($("q").value.trim()) state.like = null;
    if (searchable()) search();
  });
  $("filter-form").addEventListener("change", () => { if (searchable()) search(); });
  $("filter-form").addEventListener("submit", (ev) => { ev.preventDefault(); if (searchable()) search(); });
  $("alpha").addEventListener("input", (ev) => { setAlpha(ev.target.value); render(); saveUrl(); });
  $("alpha").addEventListener("change", () => { if (state.answer && !state.answer.fusion) search(); }); // the server re-ranks
  for (const radio of document.querySelectorAll("input[name=order]")) {
    radio.addEventListener("change", (ev) => { state.order = ev.target.value; render(); saveUrl(); });
  }
  $("more").addEventListener("click", () => {
    $("k").value = String(Math.min(state.answer.k + (state.defaults.k || 20), state.defaults.max_k));
    search();
  });
  $("like-clear").addEventListener("click", () => {
    state.like = null;
    $("like-chip").hidden = true;
    if (searchable()) search();
  });
  $("preview-like").addEventListener("click", () => searchLike($("preview").dataset.imageId));
  $("export-json").addEventListener("click", exportJson);
  $("export-csv").addEventListener("click", exportCsv);
  if (loadUrl()) search();
  render();
  document.body.dataset.ready = "1";
}

init();
