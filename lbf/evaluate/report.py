"""report.html: a self-contained page (inline CSS/JS, images as base64 PNG, no network).

Sections: metric definitions, summary tables (mean over scenes per spp, and
per scene; the best value of each row is marked), the plots, failures, and one
image comparison per (scene, spp): every method's output, the reference, the
noisy input and relMSE heat maps, with a zoomed crop, switched by buttons or
keys (1..9 pick, left/right step, e toggles the error map).

Opening ``report.html#selftest`` runs a self-test in the page (real click and
key events on the first comparison) and writes its findings as JSON into
``<pre id="selftest">``; tests read it with ``chromium --dump-dom``.
"""
from __future__ import annotations

import base64
import datetime
import html
import json
import math
from pathlib import Path

import numpy as np

from lbf.buffers import BufferError
from lbf.config import config_to_dict
from lbf.evaluate import figures
from lbf.evaluate.config import EQUAL_TIME
from lbf.evaluate.results import RELMSE_COLUMN
from lbf.evaluate.runner import Evaluation, output_path
from lbf.exr import read_buffers, read_reference, read_rgb
from lbf.fsutil import write_text_atomic
from lbf.metrics import RELMSE_EPSILON, TONEMAP_NAME, crop_border, relmse_map

REPORT_NAME = "report.html"
FIGURES_DIR = "figures"
REFERENCE, NOISY = "reference", "noisy"


def _b64(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _e(x: object) -> str:
    return html.escape(str(x), quote=True)


def _fmt(v: float, metric: str) -> str:
    if v is None or math.isnan(v):
        return "–"
    if math.isinf(v):
        return "∞"
    if metric == "relmse":
        return f"{v:.4g}"
    if metric == "psnr":
        return f"{v:.2f}"
    if metric == "ssim":
        return f"{v:.4f}"
    return f"{v:.3g}"


METRICS = (("relmse", f"relMSE (ε = {RELMSE_EPSILON:g})", min),
           ("psnr", "PSNR [dB, tonemapped]", max),
           ("ssim", "SSIM (tonemapped)", max),
           ("time_s", "method wall time [s]", None))


def _table(title: str, row_labels: list[str], methods: list[str],
           cells: dict[tuple[str, str], tuple[float, str, bool]], best_of) -> str:
    """An HTML table; cells[(row, method)] = (value, text, ranked).

    The best ranked value of each row is marked when ``best_of`` (min or max) is given.
    """
    out = [f'<table class="results"><caption>{_e(title)}</caption><thead><tr><th></th>']
    out += [f"<th>{_e(m)}</th>" for m in methods]
    out.append("</tr></thead><tbody>")
    for label in row_labels:
        vals = [cells[(label, m)][0] for m in methods if (label, m) in cells and cells[(label, m)][2]]
        vals = [v for v in vals if v is not None and not math.isnan(v)]
        best = best_of(vals) if (best_of and vals) else None
        out.append(f"<tr><th>{_e(label)}</th>")
        for m in methods:
            if (label, m) not in cells:
                out.append('<td class="na">–</td>')
                continue
            v, text, ranked = cells[(label, m)]
            mark = ranked and best is not None and v == best
            out.append(f'<td class="{"best" if mark else ""}">{_e(text)}{" ★" if mark else ""}</td>')
        out.append("</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def summary_tables(ev: Evaluation, methods: list[str]) -> str:
    """Mean over scenes per spp (and over everything), then per-scene tables, for every metric."""
    rows = [r for r in ev.rows if r.method in methods]
    n_scenes = len({r.scene for r in rows})
    spps = sorted({r.spp for r in rows})
    parts = []
    # relMSE means are dominated by a few firefly pixels/scenes: its median is shown too
    aggregates = [(metric, title, best_of, "mean", np.mean) for metric, title, best_of in METRICS]
    aggregates.insert(1, (METRICS[0][0], METRICS[0][1], METRICS[0][2], "median", np.median))
    for metric, title, best_of, agg_name, agg in aggregates:
        cells: dict[tuple[str, str], tuple[float, str, bool]] = {}
        labels = [f"{s} spp" for s in spps] + ["all spp"]
        for m in methods:
            for label, sel in [(f"{s} spp", [r for r in rows if r.spp == s]) for s in spps] + [("all spp", rows)]:
                vals = [getattr(r, metric) for r in sel if r.method == m and r.ok]
                vals = [v for v in vals if not math.isnan(v)]
                if not vals:
                    continue
                total = len({(r.scene, r.spp) for r in sel})
                value = float(agg(vals))
                text = _fmt(value, metric)
                partial = len(vals) < total
                if partial:
                    text += f" ({len(vals)}/{total})"  # over fewer rows: not comparable, not ranked
                cells[(label, m)] = (value, text, not partial)
        parts.append(_table(f"{title}: {agg_name} over {n_scenes} scenes", labels, methods, cells, best_of))
    per_scene = []
    for metric, title, best_of in METRICS:
        cells = {}
        labels = []
        for s in dict.fromkeys(r.scene for r in rows):
            for spp in spps:
                label = f"{s} @ {spp} spp"
                got = {r.method: r for r in rows if r.scene == s and r.spp == spp}
                if not got:
                    continue
                labels.append(label)
                for m, r in got.items():
                    if r.ok:
                        v = getattr(r, metric)
                        cells[(label, m)] = (v, _fmt(v, metric), True)
                    else:
                        cells[(label, m)] = (math.nan, r.status, False)
        per_scene.append(_table(f"{title} per scene", labels, methods, cells, best_of))
    return ("<h2 id='summary'>Summary</h2>" + "".join(parts)
            + "<h2 id='per-scene'>Per scene</h2>" + per_scene[0]
            + "<details><summary>PSNR, SSIM and time per scene</summary>" + "".join(per_scene[1:]) + "</details>")


def _equal_time_notes(ev: Evaluation) -> str:
    rows = [r for r in ev.rows if r.method == EQUAL_TIME]
    if not rows:
        return ""
    items = "".join(f"<li>{_e(r.scene)} @ {r.spp} spp: input {r.input_spp} spp — {_e(r.note)}</li>" for r in rows)
    return (f"<details><summary>Equal-time rows ({len(rows)}): noisy input at the spp the "
            f"{_e(ev.config.equal_time_peer)} time would buy</summary><ul>{items}</ul></details>")


def _failures(ev: Evaluation) -> str:
    bad = [r for r in ev.rows if r.status == "failed"]
    if not bad:
        return "<h2 id='failures'>Failures</h2><p>None.</p>"
    items = "".join(f"<li><b>{_e(r.method)}</b> on {_e(r.scene)} @ {r.spp} spp: <code>{_e(r.error)}</code></li>"
                    for r in bad)
    return f"<h2 id='failures'>Failures ({len(bad)} rows)</h2><ul class='failures'>{items}</ul>"


def comparison(ev: Evaluation, scene_id: str, spp: int, methods: list[str], index: int) -> str:
    """One image viewer: reference, noisy input, every ok method's output, and their relMSE maps."""
    cfg = ev.config
    scene = ev.manifest.scene(scene_id)
    b = cfg.border
    try:
        ref = crop_border(read_reference(scene.reference_path).mean, b)
        noisy_bufs = read_buffers(scene.buffer_path(spp))
        noisy = crop_border(noisy_bufs.color, b)
    except BufferError as exc:
        return f"<p class='failures'>{_e(scene_id)} @ {spp} spp: cannot show images ({_e(exc)})</p>"
    by_method = {r.method: r for r in ev.rows if r.scene == scene_id and r.spp == spp}
    sources: list[tuple[str, np.ndarray, str]] = [(REFERENCE, ref, f"reference ({scene.ref_spp} spp)")]
    noisy_row = by_method.get(NOISY)
    sources.append((NOISY, noisy, f"noisy input ({spp} spp)"))
    for m in methods:
        r = by_method.get(m)
        if m == NOISY or r is None or not r.ok:
            continue
        try:
            img = crop_border(read_rgb(output_path(ev.out_dir, scene_id, spp, m)), b)
        except BufferError:
            continue
        label = m if m != EQUAL_TIME else f"equal_time ({r.input_spp} spp)"
        sources.append((m, img, label))
    noisy_map = relmse_map(noisy, ref)
    vmin, vmax = figures.heatmap_range(noisy_map)
    zx, zy, zw, zh = figures.zoom_window(noisy_map, max(8, min(ref.shape[:2]) // 4))
    buttons, imgs = [], []
    for k, (name, img, label) in enumerate(sources):
        row = by_method.get(name) if name != REFERENCE else None
        if name == NOISY:
            row = noisy_row
        caption = label
        if name != REFERENCE:
            emap = relmse_map(img, ref)
            err = float(emap.mean())
            caption += f" — relMSE {err:.4g}"
            if row is not None and row.ok and not math.isnan(row.time_s) and name not in (NOISY, EQUAL_TIME):
                caption += f", {row.time_s:.3g} s"
            imgs.append(f'<img class="src" data-name="{_e(name)}" data-kind="error" alt="{_e(name)} error" '
                        f'data-caption="{_e(caption + " — relMSE map")}" src="{_b64(figures.heatmap_png(emap, vmin, vmax))}">')
        key = f"{k + 1}. " if k < 9 else ""
        buttons.append(f'<button type="button" class="pick" data-name="{_e(name)}">{_e(key + label)}</button>')
        imgs.append(f'<img class="src" data-name="{_e(name)}" data-kind="image" alt="{_e(name)}" '
                    f'data-caption="{_e(caption)}" src="{_b64(figures.image_png(img))}">')
    hh, ww = ref.shape[:2]
    box = (f'<div class="zoombox" style="left:{100 * zx / ww:.3f}%;top:{100 * zy / hh:.3f}%;'
           f'width:{100 * zw / ww:.3f}%;height:{100 * zh / hh:.3f}%"></div>')
    return (f'<section class="viewer" id="viewer-{index}" tabindex="0" data-zoom="{zx},{zy},{zw},{zh}">'
            f'<h3>{_e(scene_id)} ({_e(scene.family)}) @ {spp} spp</h3>'
            f'<div class="buttons">{"".join(buttons)}'
            f'<button type="button" class="errtoggle">e. error map</button></div>'
            f'<div class="stage"><div class="main">{"".join(imgs)}{box}</div>'
            f'<canvas class="zoom" width="256" height="256"></canvas></div>'
            f'<p class="caption"></p>'
            f'<p class="scale">Heat map: per-pixel relMSE, log scale {vmin:.0e} (black) to {vmax:.2g} (yellow); '
            f'zoom: {zw}×{zh} px at ({zx}, {zy}) of the cropped image, where the noisy input errs most.</p>'
            f'{_sampling_map(noisy_bufs, b)}</section>')


def _sampling_map(buffers, border: int) -> str:
    """The per-pixel sample counts of adaptively sampled input as a small picture ('' when uniform)."""
    if buffers.spp_map is None or buffers.is_uniform:
        return ""
    from lbf.sampling import sample_map_rgb

    m = crop_border(buffers.spp_map[..., None], border)[..., 0]
    return (f'<p class="sampling">Sampling map ({_e(buffers.attributes.get("adaptive", "adaptive"))}): '
            f'{int(m.min())} (dark blue) to {int(m.max())} (yellow) samples per pixel, mean {float(m.mean()):.3g}<br>'
            f'<img alt="sampling map" src="{_b64(figures.png_bytes(sample_map_rgb(m)))}"></p>')


CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222;max-width:1400px}
table.results{border-collapse:collapse;margin:.8em 0;font-size:13px}
table.results caption{text-align:left;font-weight:bold;padding:.3em 0}
table.results td,table.results th{border:1px solid #ccc;padding:3px 7px;text-align:right}
table.results thead th{background:#f0f0f0}
td.best{background:#d9f2d9;font-weight:bold} td.na{color:#aaa}
.viewer{border:1px solid #ccc;padding:.6em;margin:1em 0}
.viewer:focus{outline:2px solid #68a}
.buttons button{margin:2px;padding:3px 8px;cursor:pointer}
.buttons button.active{background:#357;color:#fff}
.buttons button.errtoggle.on{background:#a33;color:#fff}
.stage{display:flex;gap:12px;align-items:flex-start}
.main{position:relative;width:384px}
.main img{display:none;width:384px;image-rendering:pixelated}
.zoombox{position:absolute;border:1px solid #0f0;box-sizing:border-box;pointer-events:none}
.main img.shown{display:block}
canvas.zoom{width:256px;height:256px;border:1px solid #999;image-rendering:pixelated}
.failures code{color:#a00} .caption{font-weight:bold} .scale{font-size:12px;color:#555}
"""

JS = r"""
(function(){
  var viewers=[].slice.call(document.querySelectorAll('.viewer'));
  var active=viewers[0]||null;
  function state(v){return v._s||(v._s={name:null,err:false});}
  function show(v,name,err){
    var s=state(v); var imgs=v.querySelectorAll('img.src'); var hit=null, fallback=null;
    for(var i=0;i<imgs.length;i++){
      var im=imgs[i]; im.classList.remove('shown');
      if(im.dataset.name===name){ if(im.dataset.kind===(err?'error':'image')) hit=im; else fallback=im; }
    }
    hit=hit||fallback; if(!hit) return;
    hit.classList.add('shown'); s.name=name; s.err=(hit.dataset.kind==='error');
    var bs=v.querySelectorAll('button.pick');
    for(var j=0;j<bs.length;j++) bs[j].classList.toggle('active', bs[j].dataset.name===name);
    v.querySelector('button.errtoggle').classList.toggle('on', s.err);
    v.querySelector('.caption').textContent=hit.dataset.caption;
    var z=v.dataset.zoom.split(',').map(Number), c=v.querySelector('canvas.zoom'), g=c.getContext('2d');
    function draw(){ g.imageSmoothingEnabled=false; g.clearRect(0,0,c.width,c.height);
      g.drawImage(hit,z[0],z[1],z[2],z[3],0,0,c.width,c.height); }
    if(hit.complete) draw(); else hit.addEventListener('load',draw,{once:true});
  }
  function names(v){return [].map.call(v.querySelectorAll('button.pick'),function(b){return b.dataset.name;});}
  function step(v,d){var n=names(v), i=n.indexOf(state(v).name); show(v,n[(i+d+n.length)%n.length],state(v).err);}
  viewers.forEach(function(v){
    v.addEventListener('click',function(ev){
      active=v; var b=ev.target.closest('button'); if(!b) return;
      if(b.classList.contains('pick')) show(v,b.dataset.name,state(v).err);
      else if(b.classList.contains('errtoggle')) show(v,state(v).name,!state(v).err);
    });
    v.addEventListener('mouseenter',function(){active=v;});
    var n=names(v); show(v,n.length>1?n[1]:n[0],false);
  });
  document.addEventListener('keydown',function(ev){
    if(!active) return; var n=names(active);
    if(ev.key>='1'&&ev.key<='9'){var i=+ev.key-1; if(i<n.length) show(active,n[i],state(active).err);}
    else if(ev.key==='ArrowRight') step(active,1);
    else if(ev.key==='ArrowLeft') step(active,-1);
    else if(ev.key==='e'||ev.key==='E') show(active,state(active).name,!state(active).err);
    else return;
    ev.preventDefault();
  });
  window.lbfShown=function(v){var im=v.querySelector('img.src.shown');
    return im?(im.dataset.name+':'+im.dataset.kind):null;};
})();
"""

# Installed first, in <head>, so errors of any later script are caught.
ERROR_HOOK = "window.__lbfErrors=[];window.onerror=function(m,s,l){window.__lbfErrors.push(String(m)+' @'+l);};"

SELFTEST_JS = r"""
window.addEventListener('load',function(){
  if(location.hash!=='#selftest') return;
  var out={errors:window.__lbfErrors.slice(), images:0, images_loaded:0, tables:0, table_rows:0, viewers:0};
  var imgs=document.querySelectorAll('img'); out.images=imgs.length;
  for(var i=0;i<imgs.length;i++) if(imgs[i].complete&&imgs[i].naturalWidth>0) out.images_loaded++;
  out.tables=document.querySelectorAll('table.results').length;
  out.table_rows=document.querySelectorAll('table.results tbody tr').length;
  var vs=document.querySelectorAll('.viewer'); out.viewers=vs.length;
  try{
    if(vs.length){
      var v=vs[0], bs=v.querySelectorAll('button.pick');
      out.buttons=bs.length; out.before=window.lbfShown(v);
      var target=bs[0]; out.clicked=target.dataset.name;
      target.dispatchEvent(new MouseEvent('click',{bubbles:true,cancelable:true}));
      out.after_click=window.lbfShown(v);
      document.dispatchEvent(new KeyboardEvent('keydown',{key:'ArrowRight',bubbles:true}));
      out.after_right=window.lbfShown(v);
      v.querySelector('button.errtoggle').dispatchEvent(new MouseEvent('click',{bubbles:true}));
      out.after_error=window.lbfShown(v);
      document.dispatchEvent(new KeyboardEvent('keydown',{key:'1',bubbles:true}));
      out.after_key1=window.lbfShown(v);
      var c=v.querySelector('canvas.zoom'), d=c.getContext('2d').getImageData(0,0,c.width,c.height).data, nz=0;
      for(var k=0;k<d.length;k+=4) if(d[k+3]>0) nz++;
      out.zoom_pixels=nz;
    }
  }catch(e){ out.errors.push('selftest: '+e); }
  out.errors=out.errors.concat(window.__lbfErrors.slice(out.errors.length));
  var pre=document.getElementById('selftest'); pre.textContent=JSON.stringify(out); pre.dataset.done='1';
});
"""


def build_report(ev: Evaluation) -> Path:
    """Write REPORT/figures/*.png and REPORT/report.html for the rows of ``ev``; returns the page's path."""
    out = ev.out_dir
    cfg = ev.config
    methods = [m for m in ev.method_order if any(r.method == m for r in ev.rows)]
    fig_dir = out / FIGURES_DIR
    plots = [("error_vs_spp.png", figures.plot_error_vs_spp(ev.rows, methods, fig_dir / "error_vs_spp.png")),
             ("quality_vs_time.png", figures.plot_quality_vs_time(ev.rows, methods, fig_dir / "quality_vs_time.png"))]
    compare_spp = set(cfg.compare_spp) if cfg.compare_spp else None
    viewers = []
    pairs = list(dict.fromkeys((r.scene, r.spp) for r in ev.rows))
    for scene_id, spp in pairs:
        if compare_spp is None or spp in compare_spp:
            viewers.append(comparison(ev, scene_id, spp, methods, len(viewers)))
    n_ok = sum(r.ok for r in ev.rows)
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    versions = ", ".join(f"{k} {v}" for k, v in sorted(ev.manifest.versions.items()))
    head = (f"<h1>lbf evaluation</h1>"
            f"<p>Dataset <code>{_e(cfg.data)}</code> ({len(ev.scenes)} scenes{'; ' + _e(versions) if versions else ''}),"
            f" generated {now}. {len(ev.rows)} rows, {n_ok} ok.</p>"
            f"<ul><li><b>relMSE</b> = mean over pixels and channels of (x − r)² / (r² + ε), ε = {RELMSE_EPSILON:g},"
            f" on linear HDR values (CSV column <code>{RELMSE_COLUMN}</code>).</li>"
            f"<li><b>PSNR</b> (peak 1) and <b>SSIM</b> on tonemapped images: {_e(TONEMAP_NAME)}.</li>"
            f"<li>Every metric after cropping <b>{cfg.border} px</b> on every side, the same for every method;"
            f" images below show the cropped region.</li>"
            f"<li><b>time</b>: wall time of the method's denoise call on this machine (input already in memory,"
            f" after a warm-up run{'' if cfg.warmup else ' — disabled for this report'}); render time comes from"
            f" the dataset manifest.</li>"
            + (f"<li><b>equal_time</b>: the noisy input at the largest spp level of the dataset that the"
               f" {_e(cfg.equal_time_peer)} time would buy at the manifest's render cost per sample"
               f" (not re-rendered; the spp used is in each row).</li>" if cfg.equal_time else "")
            + f"<li>★ marks the best value of each row; “(n/N)” marks a mean over fewer rows than the others (not ranked).</li></ul>")
    figs = "".join(f'<figure><img class="plot" alt="{_e(n)}" src="{_b64(d)}"><figcaption>figures/{_e(n)}'
                   f'</figcaption></figure>' for n, d in plots)
    from lbf.evaluate.sampling import SAMPLING_CSS, sampling_section

    body = (head + sampling_section(ev) + summary_tables(ev, methods) + _equal_time_notes(ev)
            + "<h2 id='figures'>Figures</h2><div style='display:flex;flex-wrap:wrap;gap:1em'>" + figs + "</div>"
            + _failures(ev)
            + "<h2 id='images'>Image comparisons</h2><p>Click a button, or hover a comparison and press 1..9,"
              " ←/→, or e (error map).</p>" + "".join(viewers)
            + '<pre id="selftest" data-done="0"></pre>')
    config_json = json.dumps(config_to_dict(cfg)).replace("</", "<\\/")  # cannot close the script tag
    page = ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>lbf evaluation</title>"
            f"<script>{ERROR_HOOK}</script><style>{CSS}{SAMPLING_CSS}</style></head><body>{body}"
            f"<script>{JS}</script><script>{SELFTEST_JS}</script>"
            f"<script type='application/json' id='lbf-config'>{config_json}</script>"
            "</body></html>")
    path = out / REPORT_NAME
    write_text_atomic(path, page)
    return path
