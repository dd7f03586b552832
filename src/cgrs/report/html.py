"""``write_report``: a self-contained HTML report (one page, inline CSS, no script, no network) with its
PNGs and JPEG thumbnails beside it in one folder, which can be copied or zipped as it is."""

from __future__ import annotations

import hashlib
import html
import re
from pathlib import Path

from ..errors import DataError
from . import plots
from .model import QueryExample, RankedImage, ReportData

THUMB_SIZE = 160
CSS = """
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
"""


def _e(text: object) -> str:
    return html.escape(str(text), quote=True)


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


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def _candidate(item: RankedImage, thumbs: dict[str, str | None], after: bool) -> str:
    src = thumbs.get(item.image_id)
    image = (f'<img src="{_e(src)}" alt="{_e(item.image_id)}" width="160" height="160" loading="eager">' if src
             else '<div class="noimg">no image</div>')
    if after:
        move = item.coarse_rank - item.final_rank
        arrow = (f'<span class="up">&#9650;{move}</span>' if move > 0 else f'<span class="down">&#9660;{-move}</span>'
                 if move < 0 else "=")
        badge = f"#{item.final_rank} (was #{item.coarse_rank}) {arrow}"
    else:
        badge = f"#{item.coarse_rank}"
    caption = ""
    if after:
        lines = [line.strip() for line in (item.caption or "").split("\n") if line.strip()]
        caption = ('<div class="cap" title="caption">' + "".join(f"<div>{_e(line)}</div>" for line in lines) + "</div>"
                   if lines else '<div class="cap"><i>no caption</i></div>')
    if item.relevant:
        badge += " &#10003; relevant"
    return (f'<div class="cand{" rel" if item.relevant else ""}" data-image-id="{_e(item.image_id)}">'
            f'<div class="thumb">{image}<span class="badge">{badge}</span></div>'
            f'<div class="id">{_e(item.image_id)}</div>'
            f'<div class="scores">coarse {_fmt(item.coarse_score)} &middot; caption {_fmt(item.caption_score)} '
            f'&middot; final {_fmt(item.final_score)}</div>{caption}</div>')


def _example(example: QueryExample, thumbs: dict[str, str | None]) -> str:
    rel = ", ".join(example.relevant[:8]) + (f" (+{len(example.relevant) - 8} more)" if len(example.relevant) > 8 else "")
    return (f'<div class="query" data-query-id="{_e(example.query_id)}"><div class="text">&ldquo;{_e(example.text)}&rdquo;</div>'
            f'<div class="note">{_e(example.query_id)} &middot; relevant: {_e(rel) or "none"}'
            f'{" &middot; " + _e(example.note) if example.note else ""}</div>'
            f'<div class="row"><div class="label">coarse top-{len(example.coarse)}</div>'
            + "".join(_candidate(c, thumbs, False) for c in example.coarse) + "</div>"
            f'<div class="row"><div class="label">reranked top-{len(example.reranked)}</div>'
            + "".join(_candidate(c, thumbs, True) for c in example.reranked) + "</div></div>")


def _recall_table(data: ReportData) -> str:
    keys = [f"R@{k}" for k in data.ks]
    rows = ["<table class='recall'><tr><th>protocol</th><th>stage</th>" + "".join(f"<th>{k}</th>" for k in keys)
            + "<th>mean</th></tr>"]
    for protocol, stages in data.recall.items():
        coarse = stages.get("coarse", {})
        for stage, values in stages.items():
            cells = []
            for k in keys:
                v = values.get(k, float("nan"))
                delta = v - coarse.get(k, v)
                cls = " class='up'" if stage != "coarse" and delta > 1e-9 else " class='down'" if stage != "coarse" and delta < -1e-9 else ""
                cells.append(f"<td{cls}>{v:.2f}</td>")
            mean = sum(values.get(k, 0.0) for k in keys) / len(keys)
            rows.append(f"<tr><td class='l'>{_e(protocol)}</td><td class='l'>{_e(stage)}</td>{''.join(cells)}<td>{mean:.2f}</td></tr>")
        if protocol in data.ceiling:
            cells = "".join(f"<td>{data.ceiling[protocol].get(k, float('nan')):.2f}</td>" for k in keys)
            rows.append(f"<tr><td class='l'>{_e(protocol)}</td><td class='l'><i>maximum achievable (duplicate captions)</i></td>{cells}<td></td></tr>")
    rows.append("</table>")
    return "".join(rows)


def _per_class_table(data: ReportData) -> str:
    keys = [f"R@{k}" for k in data.ks]
    stages = [s for s in ("coarse", "rescored", "reranked") if any(s in v for v in data.per_class.values())]
    head = "<tr><th>class</th>" + "".join(f"<th>{_e(s)} {k}</th>" for s in stages for k in keys) + "</tr>"
    body = "".join(
        f"<tr><td class='l'>{_e(c)}</td>" + "".join(f"<td>{data.per_class[c].get(s, {}).get(k, float('nan')):.1f}</td>"
                                                  for s in stages for k in keys) + "</tr>"
        for c in sorted(data.per_class))
    return f"<table class='recall'>{head}{body}</table>"


def write_report(data: ReportData, out_dir: str | Path) -> Path:
    """Write ``index.html``, its PNGs and the thumbnails into ``out_dir``; returns the HTML file.

    Args:
        data: the report's content (``report_from_prepared`` fills it from ``prepare()``'s output).
        out_dir: the report folder (created; files of an earlier report there are overwritten).

    Returns:
        ``out_dir / "index.html"``.

    Example:
        >>> write_report(ReportData("t", "d", 1, 1, {}, 0.3, "none", "paper default", 20), tmp)  # doctest: +SKIP
    """
    out = Path(out_dir)
    try:
        (out / "thumbs").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"--report {out}: cannot create the report folder ({exc.strerror})") from exc
    for stale in (out / "thumbs").glob("*.jpg"):     # thumbnails of an earlier report in this folder
        stale.unlink()
    thumbs: dict[str, str | None] = {}
    for example in data.examples:
        for item in [*example.coarse, *example.reranked]:
            if item.image_id in thumbs:
                continue
            name = _thumb_name(item.image_id)
            ok = item.path is not None and make_thumbnail(Path(item.path), out / "thumbs" / name)
            thumbs[item.image_id] = f"thumbs/{name}" if ok else None

    parts = [f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>{_e(data.title)}</title>"
             f"<meta name='viewport' content='width=device-width, initial-scale=1'><style>{CSS}</style></head><body>",
             f"<h1>{_e(data.title)}</h1>",
             f"<div class='meta'>Dataset <code>{_e(data.dataset)}</code>: {data.images} images, {data.queries} queries "
             "(text to image). " + " &middot; ".join(f"{_e(role)} <code>{_e(value)}</code>" for role, value in data.models.items())
             + "</div>",
             f"<div class='fusion'>Fusion: top-{data.top_k} candidates re-ranked by <b>alpha {data.alpha:g}</b> &times; coarse + "
             f"(1 - alpha) &times; caption score, coarse normalisation <code>{_e(data.normalization)}</code>. "
             f"Alpha from: <b>{_e(data.fusion_source)}</b>."
             + (" With alpha 1 the reranked order is the coarse order: captions are shown but move nothing." if data.alpha >= 1
                else " With alpha 0 only the caption score orders the candidates." if data.alpha <= 0 else "")
             + "</div>"]
    for note in data.notes:
        parts.append(f"<p class='meta'>{_e(note)}</p>")
    parts += ["<h2>Recall@K, coarse vs reranked</h2>", _recall_table(data)]
    if data.examples:
        parts += [f"<h2>Sample queries: coarse top-{len(data.examples[0].coarse)} and reranked top-"
                  f"{len(data.examples[0].reranked)}</h2>",
                  "<p class='legend'>Green frame: a relevant image"
                  + (f" ({_e(data.relevance_protocol)} protocol)" if data.relevance_protocol else "")
                  + ". Badge: final rank and the rank before captions. Below each reranked image: the caption that "
                  "moved it and its scores.</p>"]
        parts += [_example(example, thumbs) for example in data.examples]
    if data.curves:
        plots.recall_curves(data.curve_ks, data.curves, out / "recall_curves.png", data.dataset)
        parts += ["<h2>Recall@K curves, coarse vs reranked</h2>",
                  "<img class='plot' src='recall_curves.png' alt='recall@K curves, coarse vs reranked'>"]
    if data.per_class:
        metric = f"R@{data.ks[0]}" if len(data.ks) == 1 else f"R@{data.ks[1]}"
        plots.per_class_bars(data.per_class, metric, out / "per_class.png",
                             f"{data.dataset}: {metric} per class [{data.per_class_protocol}]")
        parts += [f"<h2>Recall per class ({_e(data.per_class_protocol)} protocol)</h2>",
                  "<img class='plot' src='per_class.png' alt='recall per class'>", _per_class_table(data)]
    if data.sweep is not None:
        plots.alpha_sweep(data.sweep, out / "alpha_sweep.png", data.dataset, chosen=data.alpha)
        best = {p: data.sweep.best(p) for p in data.sweep.table}
        parts += ["<h2>Alpha sweep</h2>",
                  "<p class='meta'>Reranked recall over alpha (alpha = 1 is the coarse ranking; dotted lines: coarse). "
                  "Best alpha by mean recall on this data: " + ", ".join(f"{_e(p)} {a:g}" for p, a in best.items())
                  + ". Choosing alpha here would fit it to the data it is measured on; the alpha in use comes from "
                  f"{_e(data.fusion_source)}.</p>",
                  "<img class='plot' src='alpha_sweep.png' alt='alpha sweep'>"]
    parts.append("</body></html>")
    path = out / "index.html"
    path.write_text("\n".join(parts), encoding="utf-8")
    return path
