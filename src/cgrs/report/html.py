"""``write_report``: a self-contained HTML report (one page, inline CSS, no script, no network) with its
PNGs and JPEG thumbnails beside it in one folder, which can be copied or zipped as it is.

The page is a Jinja2 template with autoescape on: every text of a query, a caption, an id or a model is
escaped, never markup; and every text is stripped of absolute paths (a file keeps its name, or its path
inside the cgrs package), so a report names no install or home folder.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import jinja2
from markupsafe import Markup

from ..errors import DataError
from . import plots
from .model import ReportData

THUMB_SIZE = 160
PACKAGE_PARENT = Path(__file__).resolve().parents[2]
ABSOLUTE_PATH = re.compile(r"(?<![\w.~/<-])/(?:[^\s/;,()'\"<>]+/)+[^\s;,()'\"<>]*")   # two parts at least

TEMPLATE = """<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{{ data.title }}</title>
<meta name="viewport" content="width=device-width, initial-scale=1"><style>
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0 auto;max-width:1280px;padding:0 20px 40px;color:#222}
h1{font-size:1.5em;margin:18px 0 4px}h2{font-size:1.2em;margin-top:30px;border-bottom:1px solid #ddd;padding-bottom:4px}
.meta{color:#555;font-size:.9em;line-height:1.5}.meta code{background:#f3f3f3;padding:0 3px;border-radius:3px}
.fusion{background:#eef5fc;border-left:4px solid #1f77b4;padding:8px 12px;margin:10px 0;font-size:.95em}
table.recall{border-collapse:collapse;font-size:.9em;margin:8px 0}table.recall td,table.recall th{border:1px solid #ddd;padding:3px 9px;text-align:right}
table.recall th{background:#f6f6f6}table.recall td.l{text-align:left}.up{color:#1a7f37}.down{color:#cf222e}
img.plot{max-width:100%;border:1px solid #eee;margin:6px 0}
.query{border:1px solid #ddd;border-radius:6px;padding:10px 12px;margin:14px 0}
.query .text{font-size:1.05em;font-weight:600}.query .note{color:#555;font-size:.88em;margin:2px 0 6px}
.row{display:flex;gap:8px;align-items:flex-start;margin:6px 0}.row .label{width:88px;flex:none;font-size:.85em;color:#555;padding-top:4px}
.cand{width:170px;flex:none;font-size:.75em;line-height:1.3}.cand .thumb{position:relative;width:160px;height:160px;border:3px solid transparent;border-radius:4px;overflow:hidden;background:#f0f0f0}
.cand.rel .thumb{border-color:#2da44e}.cand .thumb img{width:160px;height:160px;object-fit:cover;display:block}
.cand .badge{position:absolute;top:3px;left:3px;background:rgba(0,0,0,.65);color:#fff;padding:0 5px;border-radius:3px;font-size:11px}
.cand.rel .badge{background:#2da44e}.cand .id{font-weight:600;margin-top:2px;overflow-wrap:anywhere}.cand .scores{color:#444}
.cand .cap{color:#333;margin-top:2px;max-height:6.5em;overflow:auto}.cand .cap div{border-top:1px dotted #ccc}
.noimg{width:160px;height:160px;display:flex;align-items:center;justify-content:center;color:#888}
.legend{font-size:.85em;color:#555}
</style></head><body>
{% macro score(v) %}{{ "-" if v is none else "%.3f"|format(v) }}{% endmacro %}
{% macro cand(item, after) %}{% set h = item.hit %}{% set move = h.coarse_rank - h.final_rank %}
<div class="cand{{ ' rel' if item.relevant }}" data-image-id="{{ h.image_id }}"><div class="thumb">
{%- if thumbs[h.image_id] %}<img src="{{ thumbs[h.image_id] }}" alt="{{ h.image_id }}" width="160" height="160" loading="eager">
{%- else %}<div class="noimg">no image</div>{% endif %}<span class="badge">#{{ h.final_rank if after else h.coarse_rank }}
{%- if after and not same_order %} (was #{{ h.coarse_rank }}) {% if move > 0 %}<span class="up">&#9650;{{ move }}</span>
{%- elif move < 0 %}<span class="down">&#9660;{{ -move }}</span>{% else %}={% endif %}{% endif %}
{%- if item.relevant %} &#10003; relevant{% endif %}</span></div><div class="id">{{ h.image_id }}</div>
<div class="scores">coarse {{ score(h.coarse_score if h.rescore is none else h.rescore) }} &middot; caption {{ score(h.caption_score) }}
&middot; final {{ score(h.final_score) }}</div>
{%- if after %}<div class="cap" title="caption">{% for line in (h.caption or "").splitlines()|map("trim")|select %}<div>{{ line }}</div>
{%- else %}<i>no caption</i>{% endfor %}</div>{% endif %}</div>
{% endmacro %}
<h1>{{ data.title }}</h1>
<div class="meta">Dataset <code>{{ ev.dataset }}</code>: {{ ev.images }} images, {{ ev.queries }} queries.
{% for role, value in data.models.items() %}{{ " &middot; "|safe if not loop.first }}{{ role }} <code>{{ value }}</code>{% endfor %}</div>
<div class="fusion">Fusion: top-{{ data.top_k }} candidates re-ranked by <b>alpha {{ "%g"|format(fusion.alpha) }}</b> &times; coarse +
(1 - alpha) &times; caption score, coarse normalisation <code>{{ fusion.normalization }}</code>. Alpha from: <b>{{ fusion.source }}</b>.
{% if same_order %} alpha 1: captions do not change the order, so the reranked ranking is the coarse one and each is shown once.
{% elif fusion.alpha <= 0 %} With alpha 0 only the caption score orders the candidates.{% endif %}</div>
{% for note in data.notes %}<p class="meta">{{ note }}</p>{% endfor %}
<h2>Recall@K{{ ", coarse vs reranked" if not same_order }}</h2>
<table class="recall"><tr><th>direction</th><th>protocol</th><th>stage</th>{% for k in ev.ks %}<th>R@{{ k }}</th>{% endfor %}<th>mean</th></tr>
{% for direction, protocols in ev.results.items() %}{% for protocol, stages in protocols.items() %}
{% for stage, r in stages.items() if stage not in hidden %}<tr><td class="l">{{ direction|replace("_", " ") }}</td>
<td class="l">{{ protocol }}</td><td class="l">{{ stage }}{{ " = reranked (alpha 1)" if same_order and loop.last }}</td>
{% for k in ev.ks %}{% set d = r.recalls[k] - stages["coarse"].recalls[k] %}<td{% if d > 1e-9 %} class="up"{% elif d < -1e-9 %} class="down"{% endif %}>
{{- "%.2f"|format(r.recalls[k]) }}</td>{% endfor %}<td>{{ "%.2f"|format(r.mean_recall) }}</td></tr>
{% endfor %}{% if direction == "text_to_image" and protocol in ev.ceiling %}<tr><td class="l">{{ direction|replace("_", " ") }}</td>
<td class="l">{{ protocol }}</td><td class="l"><i>maximum achievable (duplicate captions)</i></td>
{% for k in ev.ks %}<td>{{ "%.2f"|format(ev.ceiling[protocol]["R@" ~ k]) }}</td>{% endfor %}<td></td></tr>{% endif %}
{% endfor %}{% endfor %}</table>
{% if data.examples %}{% set n = data.examples[0].reranked|length %}
<h2>Sample queries: {{ "top-%d (alpha 1: captions do not change the order)"|format(n) if same_order else
"coarse top-%d and reranked top-%d"|format(data.examples[0].coarse|length, n) }}</h2>
<p class="legend">{{ data.sampling }} Green frame: a relevant image{{ " (%s protocol)"|format(data.relevance_protocol) if data.relevance_protocol }}.
Badge: {{ "the rank" if same_order else "final rank and the rank before captions" }}. Below each {{ "" if same_order else "reranked " }}image:
its caption and its scores.</p>
{% for ex in data.examples %}<div class="query" data-query-id="{{ ex.query_id }}"><div class="text">&ldquo;{{ ex.text }}&rdquo;</div>
<div class="note">{{ ex.query_id }} &middot; relevant: {{ ex.relevant[:8]|join(", ") or "none" }}
{{- " (+%d more)"|format(ex.relevant|length - 8) if ex.relevant|length > 8 }}{% if ex.note %} &middot; {{ ex.note }}{% endif %}</div>
{% if same_order %}<div class="row"><div class="label">top-{{ n }} (coarse = reranked)</div>{% for c in ex.reranked %}{{ cand(c, true) }}{% endfor %}</div>
{% else %}<div class="row"><div class="label">coarse top-{{ ex.coarse|length }}</div>{% for c in ex.coarse %}{{ cand(c, false) }}{% endfor %}</div>
<div class="row"><div class="label">reranked top-{{ ex.reranked|length }}</div>{% for c in ex.reranked %}{{ cand(c, true) }}{% endfor %}</div>
{% endif %}</div>{% endfor %}{% endif %}
{% if data.curves %}<h2>Recall@K curves{{ ", coarse vs reranked" if not same_order }} (text to image)</h2>
<img class="plot" src="recall_curves.png" alt="recall@K curves">{% endif %}
{% if per_class %}{% set stages = ["coarse", "rescored", "reranked"]|reject("in", hidden)|select("in", per_class.values()|first)|list %}
<h2>Recall per class ({{ data.per_class_protocol }} protocol)</h2><img class="plot" src="per_class.png" alt="recall per class">
<table class="recall"><tr><th>class</th>{% for s in stages %}{% for k in ev.ks %}<th>{{ s }} R@{{ k }}</th>{% endfor %}{% endfor %}</tr>
{% for c, values in per_class|dictsort %}<tr><td class="l">{{ c }}</td>{% for s in stages %}{% for k in ev.ks %}
<td>{{ "%.1f"|format(values[s]["R@" ~ k]) }}</td>{% endfor %}{% endfor %}</tr>{% endfor %}</table>{% endif %}
{% if data.sweep is not none %}<h2>Alpha sweep</h2>
<p class="meta">Reranked recall over alpha (alpha = 1 is the coarse ranking; dotted lines: coarse). Best alpha by mean recall on this
data: {% for p, a in best.items() %}{{ p }} {{ "%g"|format(a) }}{{ ", " if not loop.last }}{% endfor %}. Choosing alpha here would fit it
to the data it is measured on; the alpha in use comes from {{ fusion.source }}.</p><img class="plot" src="alpha_sweep.png" alt="alpha sweep">{% endif %}
{% if ev.timings %}<h2>Timings</h2><p class="meta">Each step of the evaluation (seconds; the stores make a rerun cheap: embeddings
and captions are computed once per image).</p><table class="recall"><tr><th>step</th><th>seconds or count</th></tr>
{% for step, v in ev.timings.items() %}<tr><td class="l">{{ step|replace("_", " ") }}</td><td>{{ "%.2f"|format(v) if v is float else v }}</td></tr>
{% endfor %}</table>{% endif %}
</body></html>
"""


def _relative(match: re.Match) -> str:
    path = Path(match.group(0))
    return path.relative_to(PACKAGE_PARENT).as_posix() if path.is_relative_to(PACKAGE_PARENT) else path.name


def _finalize(value: object) -> object:
    """Every ``{{ }}`` of the page: absolute paths in plain text become a file name (markup passes as it is)."""
    return value if isinstance(value, Markup) or not isinstance(value, str) else ABSOLUTE_PATH.sub(_relative, value)


PAGE = jinja2.Environment(autoescape=True, finalize=_finalize, undefined=jinja2.StrictUndefined).from_string(TEMPLATE)


def _thumb_name(image_id: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", image_id)[:60]
    return f"{safe}-{hashlib.sha1(image_id.encode()).hexdigest()[:8]}.jpg"


def make_thumbnail(source: Path, target: Path, size: int = THUMB_SIZE) -> bool:
    """A JPEG thumbnail of ``source`` (longest side ``size``); False when the image cannot be read."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(source) as image:
            image = image.convert("RGB")
            image.thumbnail((size, size))
            image.save(target, "JPEG", quality=85, optimize=True)
    except (OSError, UnidentifiedImageError):
        return False
    return True


def write_report(data: ReportData, out_dir: str | Path) -> Path:
    """Write ``index.html``, its PNGs and the thumbnails into ``out_dir``; returns the HTML file.

    With alpha 1 the reranked order is the coarse order: the page shows one row per query and no
    reranked stage in the tables and plots, and says why.

    Args:
        data: the report's content (``report_from_prepared`` fills it from ``prepare()``'s output).
        out_dir: the report folder (created; files of an earlier report there are overwritten).

    Returns:
        ``out_dir / "index.html"``.
    """
    out = Path(out_dir)
    try:
        (out / "thumbs").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"--report {out}: cannot create the report folder ({exc.strerror})") from exc
    for stale in (out / "thumbs").glob("*.jpg"):     # thumbnails of an earlier report in this folder
        stale.unlink()
    thumbs: dict[str, str | None] = {}
    for item in (item for example in data.examples for item in [*example.coarse, *example.reranked]):
        name = _thumb_name(item.hit.image_id)
        if item.hit.image_id not in thumbs:
            ok = item.path is not None and make_thumbnail(Path(item.path), out / "thumbs" / name)
            thumbs[item.hit.image_id] = f"thumbs/{name}" if ok else None

    ev = data.evaluation
    same_order = ev.fusion["alpha"] >= 1
    hidden = ["reranked"] if same_order else []
    shown = (lambda stages: {stage: v for stage, v in stages.items() if stage not in hidden})
    per_class = {c: shown(stages) for c, stages in data.per_class.items()}
    if data.curves:
        plots.recall_curves(data.curve_ks, {p: shown(stages) for p, stages in data.curves.items()}, out / "recall_curves.png", ev.dataset)
    if per_class:
        metric = f"R@{ev.ks[0]}" if len(ev.ks) == 1 else f"R@{ev.ks[1]}"
        plots.per_class_bars(per_class, metric, out / "per_class.png", f"{ev.dataset}: {metric} per class [{data.per_class_protocol}]")
    if data.sweep is not None:
        plots.alpha_sweep(data.sweep, out / "alpha_sweep.png", ev.dataset, chosen=ev.fusion["alpha"])
    best = {p: data.sweep.best(p) for p in data.sweep.table} if data.sweep is not None else {}
    path = out / "index.html"
    path.write_text(PAGE.render(data=data, ev=ev, fusion=ev.fusion, thumbs=thumbs, same_order=same_order, hidden=hidden,
                                per_class=per_class, best=best), encoding="utf-8")
    return path
