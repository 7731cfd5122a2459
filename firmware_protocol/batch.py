"""Batch decoding of stream frames: a buffer of many frames to numpy arrays in one pass.

No per-frame Python object on the hot path: delimiters are found with numpy, every frame's
COBS chain is walked in lock step (a Python loop over chain *depth*, vectorised over all
frames), CRCs are computed for all frames at once, and the samples of every well-formed
STREAM_DATA frame are viewed as arrays. Blocks that fail any check are dropped exactly as
the incremental FrameDecoder drops them, so both give the same samples from the same
bytes, garbage included.
"""

from __future__ import annotations

import binascii
from dataclasses import dataclass

import numpy as np

from . import PROTOCOL_VERSIONS
from .crc import _TABLE
from .framing import CRC_SIZE, HEADER_SIZE, MAX_ENCODED_FRAME
from .messages import MessageType, StreamData, StreamFlag, mask_to_axes

_CRC_TABLE = np.array(_TABLE, dtype=np.uint16)
_CRC_TABLE16: np.ndarray | None = None


def _table16() -> np.ndarray:
    """CRC state after 16 more bits, for every 16-bit (state XOR word): two bytes a step."""
    global _CRC_TABLE16
    if _CRC_TABLE16 is None:
        x = np.arange(65536, dtype=np.uint32)
        hi = _CRC_TABLE[(x >> 8) & 0xFF].astype(np.uint32)  # first byte
        state = ((x & 0xFF) << 8) ^ hi  # after the first byte, with the second byte's bits still to come
        _CRC_TABLE16 = (((state << 8) & 0xFFFF) ^ _CRC_TABLE[(state >> 8) & 0xFF]).astype(np.uint16)
    return _CRC_TABLE16
_STREAM_HEAD = StreamData.HEAD.size  # 12


@dataclass(frozen=True)
class StreamBatch:
    """Samples of one layout: counter per sample, levels (n, k) as int32, temperature in centi-degC."""

    axes_mask: int
    stream_flags: int
    counter: np.ndarray  # uint32
    levels: np.ndarray  # int32, (n, axes x (2 if FLIP else 1)): x SET, x RESET, y SET, ...
    temperature_centi_c: np.ndarray  # int16
    dropped_total: int  # the board's count in the last frame
    frames: int

    def __len__(self) -> int:
        return len(self.counter)


@dataclass(frozen=True)
class BatchResult:
    """The samples of a run of STREAM_DATA frames as numpy arrays, with the frames' accounting."""

    batches: list[StreamBatch]
    frames: int  # good frames of any type
    bad_blocks: int  # blocks dropped (COBS, length, CRC, oversize)
    other_frames: int  # good frames that are not stream data
    rest: bytes  # bytes after the last delimiter, to prepend to the next buffer

    @property
    def samples(self) -> int:
        """How many samples the batch holds."""
        return sum(len(b) for b in self.batches)


LOCKSTEP_CRC_MIN_FRAMES = 256  # below this, C's crc_hqx frame by frame beats the lock-step loop


def _crc16_each(decoded: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The same CRCs through binascii.crc_hqx (CRC-16/CCITT with init 0xFFFF is CCITT-FALSE)."""
    view = memoryview(decoded.tobytes())
    return np.fromiter((binascii.crc_hqx(view[s:s + n], 0xFFFF) for s, n in zip(starts.tolist(), lengths.tolist())),
                       dtype=np.uint16, count=len(starts))


def _crc16_frames(decoded: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """CRC-16/CCITT-FALSE of decoded[starts[i]:starts[i]+lengths[i]] for every i, in lock step."""
    crc = np.full(len(starts), 0xFFFF, dtype=np.uint16)
    order = np.argsort(-lengths, kind="stable")  # longest first: the active frames are a prefix
    s_sorted = starts[order]
    l_sorted = lengths[order]
    c = crc.copy()
    t16 = _table16()
    top = int(l_sorted[0]) if len(l_sorted) else 0
    active = len(order)
    wide = decoded.astype(np.uint16)
    for k in range(0, top - 1, 2):  # two bytes a step while both are inside the frame
        while active and l_sorted[active - 1] < k + 2:
            active -= 1
        if not active:
            break
        base = s_sorted[:active] + k
        word = (wide[base] << 8) | wide[base + 1]
        c[:active] = t16[c[:active] ^ word]
    odd = np.flatnonzero(l_sorted % 2 == 1)  # a last single byte
    if len(odd):
        byte = decoded[s_sorted[odd] + l_sorted[odd] - 1]
        head = c[odd]
        c[odd] = ((head << 8) & 0xFFFF) ^ _CRC_TABLE[((head >> 8) ^ byte) & 0xFF]
    crc[order] = c
    return crc


def decode_stream_buffer(buffer: bytes | bytearray | memoryview, carry: bytes = b"") -> BatchResult:
    """Decode every complete frame in ``carry + buffer``; bytes after the last 0x00 come back as ``rest``."""
    data = np.frombuffer(bytes(carry) + bytes(buffer), dtype=np.uint8)
    delims = np.flatnonzero(data == 0)
    if len(delims) == 0:
        return BatchResult([], 0, 0, 0, data.tobytes())
    rest = data[delims[-1] + 1:].tobytes()
    starts = np.concatenate([[0], delims[:-1] + 1])
    ends = delims  # exclusive
    lengths = ends - starts
    nonempty = lengths > 0
    starts, ends, lengths = starts[nonempty], ends[nonempty], lengths[nonempty]
    bad = 0
    oversize = lengths > MAX_ENCODED_FRAME
    bad += int(oversize.sum())
    keep = ~oversize
    starts, ends, lengths = starts[keep], ends[keep], lengths[keep]
    n = len(starts)
    if n == 0:
        return BatchResult([], 0, bad, 0, rest)

    # --- COBS: walk all chains in lock step; mark code positions ---------------------------------
    data_i = data.astype(np.int32)
    starts, ends = starts.astype(np.int32), ends.astype(np.int32)
    pos = starts.copy()
    ok = np.ones(n, dtype=bool)
    code_positions = []
    zero_targets = []  # where a group that a zero follows ends: that code byte becomes the zero
    n_codes = np.zeros(n, dtype=np.int32)
    n_zeros = np.zeros(n, dtype=np.int32)
    idx = np.arange(n, dtype=np.int32)
    p = pos
    e = ends
    while len(idx):
        code = data_i[p]
        nxt = p + code
        code_positions.append(p)
        done = nxt >= e
        over = nxt > e
        if over.any():
            ok[idx[over]] = False
        zero = (code < 0xFF) & ~done
        zero_targets.append(nxt[zero])
        n_codes[idx] += 1
        n_zeros[idx] += zero
        keep = ~done
        idx, p, e = idx[keep], nxt[keep], e[keep]
    codes = np.concatenate(code_positions)
    targets = np.concatenate(zero_targets)
    # only the bytes of blocks still in play: an oversized block's bytes must not shift the rest
    edges = np.zeros(len(data) + 1, dtype=np.int32)
    np.add.at(edges, starts, 1)
    np.add.at(edges, ends, -1)
    out_mask = np.cumsum(edges[:-1], dtype=np.int32) > 0
    out_mask[codes] = False
    out_mask[targets] = True  # a code byte that stands for a zero in the output
    out_mask[delims] = False
    values = data.copy()
    values[targets] = 0
    # each block's decoded length: its bytes, less its code bytes, plus its inserted zeros
    dec_len = np.where(ok, lengths - n_codes + n_zeros, 0)
    decoded = values[out_mask]
    full_len = lengths - n_codes + n_zeros  # what each block contributed to ``decoded``
    dec_start = np.concatenate([[0], np.cumsum(full_len)[:-1]]).astype(np.int64)

    # --- header, length, CRC ------------------------------------------------------------------------
    ok &= dec_len >= HEADER_SIZE + CRC_SIZE
    padded = np.concatenate([decoded, np.zeros(HEADER_SIZE + _STREAM_HEAD + CRC_SIZE, dtype=np.uint8)])

    def at(offset: int | np.ndarray) -> np.ndarray:
        return padded[dec_start + offset]

    version = at(0)
    msg_type = at(1)
    payload_len = at(5).astype(np.int64) | (at(6).astype(np.int64) << 8)
    ok &= dec_len == HEADER_SIZE + payload_len + CRC_SIZE
    body_len = np.where(ok, dec_len - CRC_SIZE, 0)
    crc = _crc16_frames(padded, dec_start, body_len) if n >= LOCKSTEP_CRC_MIN_FRAMES else \
        _crc16_each(padded, dec_start, body_len)
    received = at(body_len).astype(np.uint16) | (at(body_len + 1).astype(np.uint16) << 8)
    ok &= crc == received
    bad += int((~ok).sum())
    good = ok
    stream = good & (msg_type == int(MessageType.STREAM_DATA)) & np.isin(version, PROTOCOL_VERSIONS)
    other = int((good & ~stream).sum())

    # --- stream payloads -----------------------------------------------------------------------------
    batches: list[StreamBatch] = []
    sidx = np.flatnonzero(stream)
    if len(sidx):
        p0 = HEADER_SIZE
        head = padded[dec_start[sidx][:, None] + p0 + np.arange(_STREAM_HEAD)[None, :]]
        first = head[:, 0:4].copy().view("<u4").ravel()
        count = head[:, 4:6].copy().view("<u2").ravel().astype(np.int64)
        masks = head[:, 6]
        flags = head[:, 7]
        dropped = head[:, 8:12].copy().view("<u4").ravel()
        for mask, flag in sorted(set(zip(masks.tolist(), flags.tolist()))):
            n_axes = len(mask_to_axes(mask))
            per_axis = 2 if flag & StreamFlag.FLIP else 1
            size = 4 * per_axis * n_axes + 2
            sel = (masks == mask) & (flags == flag) & (payload_len[sidx] == _STREAM_HEAD + count * size)
            if not sel.any():
                bad += int(((masks == mask) & (flags == flag)).sum())
                continue
            frames = sidx[sel]
            counts = count[sel]
            total = int(counts.sum())
            # gather every sample's bytes from the decoded stream in one indexing operation
            sample_frame = np.repeat(np.arange(len(frames)), counts)
            within = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
            base = dec_start[frames][sample_frame] + p0 + _STREAM_HEAD + within * size
            raw = decoded[base[:, None] + np.arange(size)[None, :]]
            k = n_axes * per_axis
            levels = raw[:, :4 * k].copy().view("<i4").reshape(total, k)
            temperature = raw[:, 4 * k:4 * k + 2].copy().view("<i2").ravel()
            counter = (first[sel][sample_frame].astype(np.uint64) + within.astype(np.uint64)).astype(np.uint32)
            batches.append(StreamBatch(int(mask), int(flag), counter, levels, temperature,
                                       int(dropped[sel][-1]), len(frames)))
    return BatchResult(batches, int(good.sum()), bad, other, rest)
