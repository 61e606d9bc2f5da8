"""Warp kernels of the baseline JPEG encoder (:mod:`compcal_gpu.jpeg_encode` drives them).

Three launches a batch of same-sized RGB images:

1. :data:`fdct_quant`, one thread an 8x8 block: the block's samples (RGB -> YCbCr as JFIF defines
   it, chroma averaged over its subsampling cell, the image's edge pixels replicated beyond it),
   level-shifted, the 2-D DCT as two 8x8 matrix products (float32), divided by the quantisation
   table and rounded half away from zero, stored in zigzag order.
2. :data:`huffman`, one thread a restart segment (``restart`` MCUs): DC differences and AC run
   lengths through the Huffman tables, bits packed most significant first with a zero byte
   stuffed after every 0xFF, the last byte padded with ones. A segment that would outgrow its
   slot is marked (length -1) and left to another encoder.
3. :data:`pack`, one thread a segment: the segments copied end to end with an RSTn marker between
   neighbours of one image, at offsets the host computed from the lengths.
"""

import math

import warp as wp

wp.set_module_options({"enable_backward": False})

mat88 = wp.types.matrix(shape=(8, 8), dtype=wp.float32)
vec64i = wp.types.vector(length=64, dtype=wp.int32)


def _dct_values():
    c = [math.sqrt(0.5)] + [1.0] * 7
    return [0.5 * c[u] * math.cos((2 * x + 1) * u * math.pi / 16) for u in range(8) for x in range(8)]


def _zigzag_positions():
    order = sorted(((i, j) for i in range(8) for j in range(8)),
                   key=lambda p: (p[0] + p[1], p[0] if (p[0] + p[1]) % 2 else p[1]))
    pos = [0] * 64
    for z, (i, j) in enumerate(order):
        pos[i * 8 + j] = z
    return pos


#: the DCT-II matrix ``D[u, x] = c(u) / 2 cos((2 x + 1) u pi / 16)`` and the zigzag position of
#: each natural index, as compile-time constants (the 8 x 8 loops below unroll, so every index is
#: a constant and the block stays in registers)
DCT = wp.constant(mat88(*_dct_values()))
ZIGZAG_POS = wp.constant(vec64i(*_zigzag_positions()))


@wp.func
def sample(src: wp.array(dtype=wp.uint8), base: int, w: int, h: int, x: int, y: int, comp: int) -> float:
    """Component comp (0 Y, 1 Cb, 2 Cr) of the RGB pixel (x, y), clamped to the image."""
    o = base + (wp.clamp(y, 0, h - 1) * w + wp.clamp(x, 0, w - 1)) * 3
    r = float(src[o])
    g = float(src[o + 1])
    b = float(src[o + 2])
    if comp == 0:
        return 0.299 * r + 0.587 * g + 0.114 * b
    if comp == 1:
        return -0.168736 * r - 0.331264 * g + 0.5 * b + 128.0
    return 0.5 * r - 0.418688 * g - 0.081312 * b + 128.0


@wp.kernel
def fdct_quant(src: wp.array(dtype=wp.uint8), h: int, w: int, mcus_x: int, hmax: int, vmax: int, bpi: int,
               qt: wp.array2d(dtype=wp.float32), coef: wp.array2d(dtype=wp.int16)):
    """One 8x8 block.

    Args (N images, B = bpi blocks an image, MCUs of hmax x vmax luma blocks, then Cb, Cr):
        src: the images, (N, H, W, 3) uint8 RGB, contiguous, flat.
        h, w: image size; mcus_x: MCUs a row; hmax, vmax: luma blocks an MCU across and down.
        qt: (2, 64) quantisation tables (luma, chroma) in natural order.
        coef: (N * B, 64) out: quantised coefficients in zigzag order.
    """
    b = wp.tid()
    n = b // bpi
    k = b - n * bpi
    n_luma = hmax * vmax
    bpm = n_luma + 2
    mcu = k // bpm
    j = k - mcu * bpm
    my = mcu // mcus_x
    mx = mcu - my * mcus_x
    ox = mx * 8 * hmax
    oy = my * 8 * vmax
    comp = int(0)
    sh = int(1)
    sv = int(1)
    if j < n_luma:
        ox = ox + (j % hmax) * 8
        oy = oy + (j // hmax) * 8
    else:
        comp = j - n_luma + 1
        sh = hmax
        sv = vmax
    base = n * h * w * 3
    inv = 1.0 / float(sh * sv)
    # rows first: t[r, u] = sum_x s[r, x] D[u, x], a row of samples at a time
    t = mat88()
    for r in range(8):
        row = wp.vector(dtype=wp.float32, length=8)
        for c in range(8):
            acc = float(0.0)
            for dy in range(sv):
                for dx in range(sh):
                    acc += sample(src, base, w, h, ox + c * sh + dx, oy + r * sv + dy, comp)
            row[c] = acc * inv - 128.0
        for u in range(8):
            acc = float(0.0)
            for c in range(8):
                acc += row[c] * DCT[u, c]
            t[r, u] = acc
    # then columns: S[v, u] = sum_r D[v, r] t[r, u], quantised and stored at its zigzag position
    table = wp.min(comp, 1)
    for v in range(8):
        for u in range(8):
            acc = float(0.0)
            for r in range(8):
                acc += DCT[v, r] * t[r, u]
            coef[b, ZIGZAG_POS[v * 8 + u]] = wp.int16(int(wp.round(acc / qt[table, v * 8 + u])))


@wp.func
def put(out: wp.array(dtype=wp.uint8), pos: int, end: int, acc: int, nb: int, code: int, length: int):
    """Append the low ``length`` bits of ``code``: returns (pos, acc, nb) with fewer than 8 bits
    left in acc; whole bytes go to out[pos:end] (0xFF followed by a stuffed 0x00)."""
    acc = (acc << length) | (code & ((1 << length) - 1))
    nb = nb + length
    while nb >= 8:
        nb = nb - 8
        byte = (acc >> nb) & 255
        if pos < end:
            out[pos] = wp.uint8(byte)
        pos = pos + 1
        if byte == 255:
            if pos < end:
                out[pos] = wp.uint8(0)
            pos = pos + 1
    acc = acc & ((1 << nb) - 1)
    return pos, acc, nb


@wp.func
def magnitude(v: int):
    """(category, bits) of a coefficient: its bit length and the value's low bits (v - 1 for v < 0)."""
    a = wp.abs(v)
    cat = int(0)
    while a > 0:
        a = a >> 1
        cat = cat + 1
    bits = v
    if v < 0:
        bits = v - 1
    return cat, bits


@wp.kernel
def huffman(coef: wp.array2d(dtype=wp.int16), mcus: int, restart: int, n_seg: int, hmax: int, vmax: int, bpi: int,
            dc_code: wp.array2d(dtype=int), dc_len: wp.array2d(dtype=int), ac_code: wp.array2d(dtype=int),
            ac_len: wp.array2d(dtype=int), cap: int, seg: wp.array(dtype=wp.uint8), seg_len: wp.array(dtype=int)):
    """One restart segment: MCUs sg * restart .. (sg + 1) * restart - 1 (raster order, the last
    segment shorter) of image n; thread n * n_seg + sg.

    Args:
        coef: (N * B, 64) from :data:`fdct_quant`; mcus: MCUs an image; restart: MCUs a segment;
            n_seg: segments an image.
        dc_code, dc_len: (2, 16) the DC tables' codes and lengths by category (luma, chroma);
        ac_code, ac_len: (2, 256) the AC tables' by symbol (run << 4 | category).
        cap: bytes a segment slot; seg: (N * n_seg * cap,) out: the slots.
        seg_len: (N * n_seg,) out: each segment's length in bytes, -1 where it outgrew its slot.
    """
    i = wp.tid()
    n = i // n_seg
    sg = i - n * n_seg
    n_luma = hmax * vmax
    bpm = n_luma + 2
    start = i * cap
    end = start + cap
    pos = start
    acc = int(0)
    nb = int(0)
    p0 = int(0)
    p1 = int(0)
    p2 = int(0)
    m0 = sg * restart
    for m in range(m0, wp.min(m0 + restart, mcus)):
        first = n * bpi + m * bpm
        for j in range(bpm):
            b = first + j
            comp = wp.max(j - n_luma + 1, 0)
            t = wp.min(comp, 1)
            dc = int(coef[b, 0])
            pred = p0
            if comp == 1:
                pred = p1
            elif comp == 2:
                pred = p2
            if comp == 0:
                p0 = dc
            elif comp == 1:
                p1 = dc
            else:
                p2 = dc
            cat, bits = magnitude(dc - pred)
            pos, acc, nb = put(seg, pos, end, acc, nb, dc_code[t, cat], dc_len[t, cat])
            if cat > 0:
                pos, acc, nb = put(seg, pos, end, acc, nb, bits, cat)
            run = int(0)
            for z in range(1, 64):
                v = int(coef[b, z])
                if v == 0:
                    run = run + 1
                else:
                    while run > 15:
                        pos, acc, nb = put(seg, pos, end, acc, nb, ac_code[t, 240], ac_len[t, 240])
                        run = run - 16
                    cat, bits = magnitude(v)
                    sym = run * 16 + cat
                    pos, acc, nb = put(seg, pos, end, acc, nb, ac_code[t, sym], ac_len[t, sym])
                    pos, acc, nb = put(seg, pos, end, acc, nb, bits, cat)
                    run = 0
            if run > 0:
                pos, acc, nb = put(seg, pos, end, acc, nb, ac_code[t, 0], ac_len[t, 0])
    if nb > 0:
        pos, acc, nb = put(seg, pos, end, acc, nb, (1 << (8 - nb)) - 1, 8 - nb)
    if pos > end:
        seg_len[i] = -1
    else:
        seg_len[i] = pos - start


@wp.kernel
def pack(seg: wp.array(dtype=wp.uint8), seg_len: wp.array(dtype=int), cap: int, n_seg: int,
         offset: wp.array(dtype=int), out: wp.array(dtype=wp.uint8)):
    """Segment i copied to out[offset[i]:], followed by RST(sg mod 8) unless it is its image's last.

    Args:
        seg, seg_len, cap: as :data:`huffman` wrote them (every length >= 0 here).
        n_seg: segments an image; offset: (N * n_seg,) where each segment goes.
        out: the packed entropy-coded data of every image.
    """
    i = wp.tid()
    src = i * cap
    dst = offset[i]
    m = seg_len[i]
    for k in range(m):
        out[dst + k] = seg[src + k]
    sg = i % n_seg
    if sg < n_seg - 1:
        out[dst + m] = wp.uint8(255)
        out[dst + m + 1] = wp.uint8(0xD0 + sg % 8)
