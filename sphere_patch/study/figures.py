"""The numbers and figures of ``sphere-patch compare`` (:mod:`sphere_patch.study.compare`):
luminance differences tested against each panel's own noise (block t statistics,
:func:`measure`), the labelled side-by-side grid, the zoomed windows and the difference figure.
"""

from __future__ import annotations

import numpy as np

#: |t| beyond which a block's difference counts as real (:func:`measure`'s blocks_differ)
T_LIMIT = 6.0


# ----------------------------------------------------------------------------------------
# Statistics and figures
# ----------------------------------------------------------------------------------------

def luminance(img):
    return img[..., 0] * 0.2126 + img[..., 1] * 0.7152 + img[..., 2] * 0.0722


def block_t(a, b, block=8):
    """Per-block t statistics of mean(a) - mean(b) over luminance; a, b: (P, H, W, 3)
    stacks of independent passes (the statistic of tests/test_render.py)."""
    P, H, W, _ = a.shape
    block = max(1, min(block, H, W))

    def blocks(x):
        x = luminance(x[:, :H - H % block, :W - W % block])
        return x.reshape(x.shape[0], H // block, block, W // block, block).mean(axis=(2, 4))
    ba, bb = blocks(a), blocks(b)
    diff = ba.mean(0) - bb.mean(0)
    se = np.sqrt(ba.var(0, ddof=1) / len(ba) + bb.var(0, ddof=1) / len(bb))
    return diff / np.maximum(se, 1e-6 * np.abs(ba.mean(0)).max() + 1e-12)


def measure(stack, base_stack):
    """Image numbers of one panel against the base: ``mean_abs_diff`` (mean |luminance
    difference| over the mean base luminance), ``noise_floor`` (what noise alone gives for
    it: sqrt(2/pi) x the standard error of the difference, averaged the same way),
    ``blocks_differ`` (fraction of 8x8 blocks with |t| > 6) and ``max_abs_t``."""
    la, lb = luminance(stack), luminance(base_stack)
    scale = float(lb.mean())
    diff = la.mean(0) - lb.mean(0)
    se = np.sqrt(la.var(0, ddof=1) / len(la) + lb.var(0, ddof=1) / len(lb))
    t = block_t(stack, base_stack)
    return {"mean_abs_diff": float(np.abs(diff).mean() / scale),
            "noise_floor": float(np.sqrt(2 / np.pi) * se.mean() / scale),
            "blocks_differ": float((np.abs(t) > T_LIMIT).mean()),
            "max_abs_t": float(np.abs(t).max())}


def _font(size):
    from PIL import ImageFont
    try:
        return ImageFont.load_default(size=size)
    except TypeError:                      # old pillow: bitmap font only
        return ImageFont.load_default()


def labelled_grid(tiles, labels, columns, title=None, scale=1, min_width=180):
    """PIL image: tiles (list of uint8 (h, w, 3)) in a grid with a label above each."""
    from PIL import Image, ImageDraw

    h, w = tiles[0].shape[:2]
    scale = max(int(scale), -(-min_width // w))        # room for a readable label
    h, w = h * scale, w * scale
    fs = max(10, min(15, w // 17))
    lab = fs + 6
    top = (fs + 10) if title else 0
    rows = -(-len(tiles) // columns)
    out = Image.new("RGB", (columns * w, top + rows * (h + lab)), (255, 255, 255))
    draw = ImageDraw.Draw(out)
    font = _font(fs)
    if title:
        draw.text((4, 3), title, fill=(0, 0, 0), font=_font(fs + 2))
    for k, (tile, label) in enumerate(zip(tiles, labels)):
        r, c = divmod(k, columns)
        im = Image.fromarray(tile)
        if scale != 1:
            im = im.resize((w, h), Image.NEAREST)
        x, y = c * w, top + r * (h + lab)
        out.paste(im, (x, y + lab))
        f = font
        for size in range(fs, 7, -1):                  # shrink a label that does not fit
            f = _font(size)
            if draw.textlength(label, font=f) <= w - 6:
                break
        draw.text((x + 3, y + 2), label, fill=(0, 0, 0), font=f)
    return out


def pick_windows(means, cov_union, cov_base, size, shadow=None):
    """Top-left corners of a silhouette window and of a shadow-edge window (size x size).

    Silhouette: centred on the base silhouette, where the panels disagree most (window sum of
    the per-pixel standard deviation across panels of the 3x3-smoothed luminance). Shadow
    edge: among windows that hold no object pixel (every panel's coverage, dilated by 2
    pixels), the one with the strongest edges in the base's smoothed luminance plus the most
    disagreement between panels (each term scaled by its maximum)."""
    from scipy.ndimage import maximum_filter, uniform_filter

    H, W = cov_base.shape
    size = min(size, H, W)
    lum = [uniform_filter(luminance(m), 3, mode="nearest") for m in means]
    spread = np.stack(lum).std(axis=0)
    base = lum[-1] if len(lum) else spread
    gy, gx = np.gradient(base)
    grad = np.hypot(gx, gy)
    win = lambda x: uniform_filter(x, size, mode="constant")
    s_spread, s_grad = win(spread), win(grad)
    obj = win((maximum_filter(cov_union, 5) > 0).astype(float))
    half = size // 2
    valid = np.zeros((H, W), bool)
    valid[half:H - (size - half) + 1, half:W - (size - half) + 1] = True
    cy_, cx_ = np.gradient(cov_base)
    edge = np.hypot(cx_, cy_) > 0
    norm = lambda x: x / max(float(x[valid].max()) if valid.any() else 1.0, 1e-12)
    if shadow is not None and shadow.any() and not shadow.all():
        sy, sx = np.gradient(shadow.astype(float))
        sedge = (np.hypot(sx, sy) > 0) & (maximum_filter(edge, 3) == 0)   # not the outline
        cast = sedge & (maximum_filter(cov_union, 5) == 0)                  # on the floor
        if (valid & cast).any():
            sedge = cast
        shadow_choice = (valid & sedge, s_spread)
    else:
        shadow_choice = (valid & (obj < 1e-6), norm(s_grad) + norm(s_spread))
    out = []
    for allowed, score in ((valid & edge, s_spread), shadow_choice):
        if not allowed.any():
            allowed = valid
        sc = np.where(allowed, score, -np.inf)
        cy, cx = np.unravel_index(int(np.argmax(sc)), sc.shape)
        out.append((int(cy - half), int(cx - half), size))
    return out


def difference_figure(path, panels, means, base_key, labels, title):
    """Signed luminance difference (panel - base) per panel, shared symmetric colour scale
    (99.5th percentile of |difference|), with a colour bar."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in panels if k != base_key]
    base = luminance(means[base_key])
    diffs = [luminance(means[k]) - base for k in keys]
    vmax = float(np.percentile(np.abs(np.stack(diffs)), 99.5)) or 1e-6
    cols = min(4, len(keys))
    rows = -(-len(keys) // cols)
    H, W = base.shape
    fig_w = 2.4 * cols + 0.8
    fig, axes = plt.subplots(rows, cols, figsize=(fig_w, 2.4 * rows * H / W + 0.55 * rows + 0.3),
                             squeeze=False, dpi=100)
    im = None
    for ax in axes.ravel():
        ax.axis("off")
    for ax, k, dimg in zip(axes.ravel(), keys, diffs):
        im = ax.imshow(dimg, cmap="RdBu_r", vmin=-vmax, vmax=vmax, interpolation="nearest")
        ax.set_title(labels[k], fontsize=7.5)
    fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0.01, right=0.9, top=0.86 if rows == 1 else 0.9, bottom=0.02,
                        wspace=0.04, hspace=0.2)
    cax = fig.add_axes([0.92, 0.1, 0.015, 0.75])
    cb = fig.colorbar(im, cax=cax)
    cb.set_label("luminance difference", fontsize=7)
    cb.ax.tick_params(labelsize=6)
    fig.savefig(path)
    plt.close(fig)
