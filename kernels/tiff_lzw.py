"""Warp kernels of the TIFF strip codec (:mod:`compcal_gpu.gpu_tiff` drives them).

A TIFF image is a list of strips, each a few rows coded on its own (LZW: a fresh string table a
strip), so one GPU thread codes one strip and a batch of 1080p images with one-row strips runs
tens of thousands of threads. Sample bytes are in the file's byte order; in the image arrays
they are native (little-endian) uint8 or uint16, handled here as bytes.

Decoding: :data:`lzw_decode` (a thread a strip: the codes into the strip's bytes; a code's string
is copied from where it was first written, so the string table holds only an offset and a
length a code) then :data:`rows_in` (a thread a row: file byte order to native, horizontal
predictor undone). Uncompressed strips go to :data:`rows_in` directly.

Encoding: :data:`lzw_encode` (a thread a strip: predictor and byte order applied on the fly, the
string table a hash table of :data:`HASH_SLOTS` slots) into fixed slots, then :data:`pack` (32
threads a strip) copies them end to end; :data:`rows_out` writes uncompressed strips.

LZW as TIFF 6.0 and libtiff code it: codes MSB first, 9 to 12 bits, Clear (256) at the start of
every strip and when the table reaches 4094 entries, end of information (257) last, the code
width growing one code early (when the next free code reaches 2^bits - 1).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

CLEAR = wp.constant(256)
EOI = wp.constant(257)
FIRST_FREE = wp.constant(258)
#: string-table entries after which the encoder clears the table (libtiff: 4094)
TABLE_FULL = wp.constant(4094)
#: slots of an encoding thread's hash table (4094 codes at most: half full at worst)
HASH_BITS = wp.constant(13)
#: 2^32 / golden ratio, the multiplier of Fibonacci hashing
FIBONACCI = wp.constant(wp.uint32(0x9E3779B9))
HASH_SLOTS = 1 << 13
HASH_MASK = wp.constant(HASH_SLOTS - 1)
#: decoded bytes a strip may hold (a decode table entry keeps a 20-bit offset)
MAX_STRIP_BYTES = 1 << 20
LANES = 32


@wp.func
def get_sample(buf: wp.array(dtype=wp.uint8), at: int, bps: int, big: int) -> int:
    """The ``bps``-byte unsigned sample at byte ``at`` (``big``: most significant byte first)."""
    if bps == 1:
        return int(buf[at])
    if big != 0:
        return (int(buf[at]) << 8) | int(buf[at + 1])
    return int(buf[at]) | (int(buf[at + 1]) << 8)


@wp.func
def put_sample(buf: wp.array(dtype=wp.uint8), at: int, v: int, bps: int, big: int):
    if bps == 1:
        buf[at] = wp.uint8(v & 255)
    elif big != 0:
        buf[at] = wp.uint8((v >> 8) & 255)
        buf[at + 1] = wp.uint8(v & 255)
    else:
        buf[at] = wp.uint8(v & 255)
        buf[at + 1] = wp.uint8((v >> 8) & 255)


@wp.func
def read_code(src: wp.array(dtype=wp.uint8), s0: int, nbytes: int, bit: int, nbits: int) -> int:
    """``nbits`` bits (at most 12: three bytes) at bit ``bit`` of the strip at ``s0``, MSB first."""
    at = bit >> 3
    word = int(src[s0 + at]) << 16
    if at + 1 < nbytes:
        word = word | (int(src[s0 + at + 1]) << 8)
    if at + 2 < nbytes:
        word = word | int(src[s0 + at + 2])
    return (word >> (24 - (bit & 7) - nbits)) & ((1 << nbits) - 1)


@wp.kernel
def lzw_decode(src: wp.array(dtype=wp.uint8), strip_src: wp.array(dtype=int), strip_len: wp.array(dtype=int),
               strip_dst: wp.array(dtype=int), strip_size: wp.array(dtype=int), table: wp.array(dtype=wp.uint32),
               raw: wp.array(dtype=wp.uint8), status: wp.array(dtype=int)):
    """Strip i: ``strip_len[i]`` coded bytes at ``src[strip_src[i]:]`` decoded into
    ``raw[strip_dst[i]:]``, ``strip_size[i]`` bytes.

    Args:
        table: (4096 * S,) scratch, code c of strip i at ``c * S + i`` (S strips in the launch).
        status: (S,) out: 0 decoded; 1 a code not in the table; 2 fewer bytes than the strip holds.
    """
    i = wp.tid()
    n = strip_src.shape[0]
    s0 = strip_src[i]
    nbytes = strip_len[i]
    d0 = strip_dst[i]
    want = strip_size[i]
    total_bits = nbytes * 8
    bit = int(0)
    nbits = int(9)
    nxt = int(FIRST_FREE)
    prev_start = int(-1)
    prev_len = int(0)
    pos = int(0)
    err = int(0)
    while bit + nbits <= total_bits and pos < want:
        code = read_code(src, s0, nbytes, bit, nbits)
        bit = bit + nbits
        if code == CLEAR:
            nbits = 9
            nxt = FIRST_FREE
            prev_start = -1
            continue
        if code == EOI:
            break
        length = int(1)
        if code < 256:
            raw[d0 + pos] = wp.uint8(code)
        elif code < nxt:
            e = table[code * n + i]
            off = int(e & wp.uint32(0xFFFFF))
            length = int(e >> wp.uint32(20))
            for k in range(wp.min(length, want - pos)):
                raw[d0 + pos + k] = raw[d0 + off + k]
        elif code == nxt and prev_start >= 0:  # the string being defined: prev + its first byte
            length = prev_len + 1
            for k in range(wp.min(prev_len, want - pos)):
                raw[d0 + pos + k] = raw[d0 + prev_start + k]
            if pos + prev_len < want:
                raw[d0 + pos + prev_len] = raw[d0 + prev_start]
        else:
            err = 1
            break
        if prev_start >= 0 and nxt < 4096:
            # prev's string followed by this one's first byte, which is where prev's ends
            table[nxt * n + i] = wp.uint32(prev_start) | (wp.uint32(prev_len + 1) << wp.uint32(20))
            nxt = nxt + 1
            if nxt >= (1 << nbits) - 1 and nbits < 12:
                nbits = nbits + 1
        prev_start = pos
        prev_len = length
        pos = pos + length
    if err == 0 and pos < want:
        err = 2
    status[i] = err


@wp.kernel
def rows_in(buf: wp.array(dtype=wp.uint8), row_src: wp.array(dtype=int), samples: int, channels: int, bps: int,
            predictor: int, big: int, out: wp.array(dtype=wp.uint8)):
    """Row r (of all images, in order): ``samples`` samples in file order at ``buf[row_src[r]:]``
    into native samples at ``out[r * samples * bps:]``, the horizontal predictor (2) undone."""
    r = wp.tid()
    s = row_src[r]
    o = r * samples * bps
    mask = (1 << (8 * bps)) - 1
    for k in range(samples):
        v = get_sample(buf, s + k * bps, bps, big)
        if predictor == 2 and k >= channels:
            v = (v + get_sample(out, o + (k - channels) * bps, bps, 0)) & mask
        put_sample(out, o + k * bps, v, bps, 0)


@wp.kernel
def rows_out(img: wp.array(dtype=wp.uint8), samples: int, bps: int, big: int, row_dst: wp.array(dtype=int),
             out: wp.array(dtype=wp.uint8)):
    """Row r's native samples (at ``img[r * samples * bps:]``) in file byte order at
    ``out[row_dst[r]:]`` (uncompressed strips)."""
    r = wp.tid()
    s = r * samples * bps
    d = row_dst[r]
    for k in range(samples):
        put_sample(out, d + k * bps, get_sample(img, s + k * bps, bps, 0), bps, big)


@wp.func
def put_code(out: wp.array(dtype=wp.uint8), pos: int, end: int, acc: int, nb: int, code: int, nbits: int):
    """Append ``nbits`` bits of ``code`` (MSB first) to the bit accumulator; whole bytes to out."""
    acc = (acc << nbits) | code
    nb = nb + nbits
    while nb >= 8:
        nb = nb - 8
        if pos < end:
            out[pos] = wp.uint8((acc >> nb) & 255)
        pos = pos + 1
    acc = acc & ((1 << nb) - 1)
    return pos, acc, nb


@wp.func
def hash_slot(key: wp.uint32) -> int:
    """The home slot of a (prefix code, byte) key: Fibonacci hashing (Knuth's multiplicative
    method), which spreads the keys of a strip evenly; compress's ``(byte << s) ^ code`` piles
    them into runs that linear probing walks for hundreds of slots."""
    return int((key * FIBONACCI) >> wp.uint32(32 - HASH_BITS))


@wp.kernel
def zero_words(a: wp.array(dtype=wp.uint32)):
    """Clear ``a`` (launched on a worker's own stream: ``array.zero_()`` takes the device's current
    stream, one for every thread)."""
    a[wp.tid()] = wp.uint32(0)


@wp.func
def clear_table(table: wp.array(dtype=wp.uint32), n: int, i: int):
    for h in range(HASH_SLOTS):
        table[h * n + i] = wp.uint32(0)


@wp.kernel
def lzw_encode(img: wp.array(dtype=wp.uint8), height: int, samples: int, channels: int, bps: int, predictor: int,
               big: int, rows_per_strip: int, strips: int, table: wp.array(dtype=wp.uint32), cap: int,
               slots: wp.array(dtype=wp.uint8), slot_len: wp.array(dtype=int)):
    """Strip i (strip ``i % strips`` of image ``i // strips``): its rows' samples (native, at
    ``img[(image * height + row) * samples * bps:]``), horizontally differenced where
    ``predictor`` is 2 and in file byte order, LZW-coded into ``slots[i * cap:]``.

    Args:
        table: (HASH_SLOTS * S,) scratch, zero on entry (slot h of strip i at ``h * S + i``);
            an entry is ``(prefix code << 20 | byte << 12 | code)``, 0 empty.
        slot_len: (S,) out: coded bytes, -1 where they outgrew the slot.
    """
    i = wp.tid()
    n = slot_len.shape[0]
    image = i // strips
    r0 = (i - image * strips) * rows_per_strip
    r1 = wp.min(r0 + rows_per_strip, height)
    start = i * cap
    end = start + cap
    mask = (1 << (8 * bps)) - 1
    pos, acc, nb = put_code(slots, start, end, int(0), int(0), CLEAR, 9)
    nbits = int(9)
    nxt = int(FIRST_FREE)
    ent = int(-1)
    for r in range(r0, r1):
        base = (image * height + r) * samples * bps
        for k in range(samples):
            v = get_sample(img, base + k * bps, bps, 0)
            if predictor == 2 and k >= channels:
                v = (v - get_sample(img, base + (k - channels) * bps, bps, 0)) & mask
            for b in range(bps):
                c = v & 255
                if bps == 2:
                    if big != 0:
                        c = (v >> (8 - 8 * b)) & 255
                    else:
                        c = (v >> (8 * b)) & 255
                if ent < 0:
                    ent = c
                else:
                    key = wp.uint32((ent << 8) | c)
                    h = hash_slot(key)
                    found = int(-1)
                    e = table[h * n + i]
                    while e != wp.uint32(0):
                        if (e >> wp.uint32(12)) == key:
                            found = int(e & wp.uint32(4095))
                            break
                        h = (h + 1) & HASH_MASK
                        e = table[h * n + i]
                    if found >= 0:
                        ent = found
                    else:
                        pos, acc, nb = put_code(slots, pos, end, acc, nb, ent, nbits)
                        table[h * n + i] = (key << wp.uint32(12)) | wp.uint32(nxt)
                        nxt = nxt + 1
                        if nxt == TABLE_FULL:
                            pos, acc, nb = put_code(slots, pos, end, acc, nb, CLEAR, nbits)
                            clear_table(table, n, i)
                            nxt = FIRST_FREE
                            nbits = 9
                        elif nxt > (1 << nbits) - 1:
                            nbits = nbits + 1
                        ent = c
    if ent >= 0:
        pos, acc, nb = put_code(slots, pos, end, acc, nb, ent, nbits)
        # the decoder adds an entry for this code before it reads the end code: its width follows
        nxt = nxt + 1
        if nxt == TABLE_FULL:
            pos, acc, nb = put_code(slots, pos, end, acc, nb, CLEAR, nbits)
            nbits = 9
        elif nxt > (1 << nbits) - 1:
            nbits = nbits + 1
    pos, acc, nb = put_code(slots, pos, end, acc, nb, EOI, nbits)
    if nb > 0:
        pos, acc, nb = put_code(slots, pos, end, acc, nb, 0, 8 - nb)
    if pos > end:
        slot_len[i] = -1
    else:
        slot_len[i] = pos - start


@wp.kernel
def pack(slots: wp.array(dtype=wp.uint8), slot_len: wp.array(dtype=int), cap: int, offset: wp.array(dtype=int),
         out: wp.array(dtype=wp.uint8)):
    """Slot i's ``slot_len[i]`` bytes to ``out[offset[i]:]``, :data:`LANES` threads a slot (thread
    ``i * LANES + lane`` copies bytes lane, lane + LANES, ...)."""
    t = wp.tid()
    i = t // LANES
    src = i * cap
    dst = offset[i]
    for k in range(t - i * LANES, slot_len[i], LANES):
        out[dst + k] = slots[src + k]
