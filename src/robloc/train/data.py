"""Training's augmentation: a few vectorised tensor operations on a batch of decoded frames
(``robloc.dataset.decoded``), each drawn from a generator so that a batch is fixed by (seed, step).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from robloc.warp import PAD_GREY


def photometric(images: torch.Tensor, generator: torch.Generator, strength: float = 1.0) -> torch.Tensor:
    """Label-preserving colour changes per image, vectorised: brightness, contrast, saturation, noise."""
    if strength <= 0:
        return images
    b = images.shape[0]

    def uniform(lo: float, hi: float) -> torch.Tensor:
        return (lo + (hi - lo) * torch.rand(b, 1, 1, 1, generator=generator)).to(images.dtype)

    s = strength
    grey = images.mean(1, keepdim=True)
    images = grey + (images - grey) * uniform(1 - 0.3 * s, 1 + 0.3 * s)  # saturation
    mean = images.mean((1, 2, 3), keepdim=True)
    images = mean + (images - mean) * uniform(1 - 0.25 * s, 1 + 0.25 * s)  # contrast
    images = images + uniform(-0.15 * s, 0.15 * s)  # brightness
    noise = torch.randn(images.shape, generator=generator, dtype=images.dtype) * uniform(0, 0.02 * s)
    return (images + noise).clamp_(0, 1).contiguous(memory_format=torch.channels_last)


def backdrop(images: torch.Tensor, masks: torch.Tensor, generator: torch.Generator, probability: float) -> torch.Tensor:
    """What real labs put behind a robot and renders do not, each image with ``probability``, vectorised: a block
    of 15-60 % of each side, anywhere, drawn behind the robot (on the pixels ``masks`` (B, H, W) leaves off it):
    half of them a sunlit window (near white, burnt out) whose glare also veils the robot's pixels beside it
    (the block blurred over a tenth of the image's side, 30-80 % of it added), the others a flat saturated colour
    (a red cabinet, a blue rack). On real photos the close look's mask runs into exactly these: a backlit window
    behind the arm, a red object on the sill (docs/geometry.md, "The box from the close look's mask"). Labels
    stay: the robot is where it was, and nothing is in front of it."""
    if probability <= 0:
        return images
    b, c, h, w = images.shape
    dtype = images.dtype

    def uniform(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return (lo + (hi - lo) * torch.rand(b, *shape, generator=generator)).to(dtype)

    on = torch.rand(b, generator=generator) < probability
    window = torch.rand(b, generator=generator) < 0.5
    side_u, side_v = uniform(0.15, 0.6) * w, uniform(0.15, 0.6) * h
    cu, cv = uniform(0, 1) * w, uniform(0, 1) * h
    inside_u = (torch.arange(w, dtype=dtype)[None] - cu[:, None]).abs() < side_u[:, None] / 2
    inside_v = (torch.arange(h, dtype=dtype)[None] - cv[:, None]).abs() < side_v[:, None] / 2
    block = (inside_v[:, :, None] & inside_u[:, None, :] & on[:, None, None])[:, None].to(dtype)  # (B, 1, H, W)
    hue = torch.rand(b, c, 1, 1, generator=generator).to(dtype)
    colour = hue / hue.amax(1, keepdim=True).clamp(min=1e-3) * uniform(0.5, 0.9)[:, None, None, None]
    white = uniform(0.92, 1.0)[:, None, None, None].expand(b, c, 1, 1)
    fill = torch.where(window[:, None, None, None], white, colour)
    behind = block * (1 - masks[:, None].to(dtype))
    images = images + behind * (fill - images)
    strength = uniform(0.3, 0.8)  # drawn for every image (the generator's stream stays one), used on windows
    glaring = torch.nonzero(on & window).flatten()
    if len(glaring):  # the glare: the window block blurred (a box filter, twice, each a row then a column)
        r = max(1, round(0.1 * max(h, w)))
        glow = block[glaring]
        for _ in range(2):
            glow = F.avg_pool2d(glow, (1, 2 * r + 1), stride=1, padding=(0, r), count_include_pad=False)
            glow = F.avg_pool2d(glow, (2 * r + 1, 1), stride=1, padding=(r, 0), count_include_pad=False)
        veil = glow * strength[glaring, None, None, None]
        images[glaring] += veil * (1 - images[glaring])
    return images.clamp_(0, 1).contiguous(memory_format=torch.channels_last)


def robot_look(
    images: torch.Tensor, masks: torch.Tensor, generator: torch.Generator, probability: float
) -> torch.Tensor:
    """The robot's own look changed apart from its scene's, each image with ``probability``, vectorised: the robot
    pixels (``masks`` (B, H, W), 1 on the robot) get a brightness gain (0.35-1.4, log-uniform: a backlit real
    robot is darker against its scene than any render's), a tint per channel (+-10 %) and a saturation change
    (0.5-1.2). Global changes (``photometric``) keep the robot's contrast with its scene; real photos break
    exactly that: the shipped close look read a real UR10 from true boxes as the right type on 20 % of photos,
    on 80 % once the robot's pixels were levelled to its render's brightness (``benchmarks/twin_gap.py``)."""
    if probability <= 0:
        return images
    b, c = images.shape[:2]
    dtype = images.dtype
    on = (torch.rand(b, generator=generator) < probability).to(dtype)[:, None, None, None]
    gain = torch.exp(np.log(0.35) + (np.log(1.4) - np.log(0.35)) * torch.rand(b, 1, 1, 1, generator=generator))
    tint = 1 + 0.1 * (2 * torch.rand(b, c, 1, 1, generator=generator) - 1)
    saturation = 0.5 + 0.7 * torch.rand(b, 1, 1, 1, generator=generator)
    grey = images.mean(1, keepdim=True)
    looked = ((grey + (images - grey) * saturation.to(dtype)) * (gain * tint).to(dtype)).clamp(0, 1)
    robot = masks[:, None].to(dtype) * on
    return (images + robot * (looked - images)).contiguous(memory_format=torch.channels_last)


def sensor_and_lens(images: torch.Tensor, generator: torch.Generator, probability: float) -> torch.Tensor:
    """What renders get wrong about real cameras, each applied to an image with ``probability``, vectorised:
    white balance (a gain per channel), gamma, blur (a Gaussian of 0.5-1.5 px), resampling down and back up
    (a camera with fewer pixels, or a zoomed crop), and a cutout (a grey or noise block on the image). Labels
    stay: nothing moves. No mirror flips: a mirrored UR is not a UR (its offsets change side)."""
    if probability <= 0:
        return images
    b, c, h, w = images.shape
    dtype = images.dtype

    def chosen() -> torch.Tensor:
        return (torch.rand(b, generator=generator) < probability)[:, None, None, None]

    def uniform(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return (lo + (hi - lo) * torch.rand(b, *shape, generator=generator)).to(dtype)

    gains = uniform(0.8, 1.2, c)[:, :, None, None]
    images = torch.where(chosen(), images * gains, images).clamp(0, 1)
    gamma = torch.exp(uniform(-0.4, 0.4))[:, None, None, None]
    images = torch.where(chosen(), images.clamp(min=1e-4) ** gamma, images)
    sigma = float(0.5 + torch.rand(1, generator=generator))  # one kernel per batch: a batched convolution
    radius = max(1, round(2 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=dtype)
    k1 = torch.exp(-(x**2) / (2 * sigma**2))
    k1 = k1 / k1.sum()
    images = torch.where(chosen(), separable_blur(images, k1), images)
    factor = float(1.5 + 2.0 * torch.rand(1, generator=generator))
    small = F.interpolate(images, size=(max(4, round(h / factor)), max(4, round(w / factor))), mode="area")
    images = torch.where(chosen(), F.interpolate(small, size=(h, w), mode="bilinear", align_corners=False), images)
    # cutout: a block of 10-35 % of each side, grey or noise, anywhere (something in front of the robot)
    side_u, side_v = uniform(0.1, 0.35) * w, uniform(0.1, 0.35) * h
    cu, cv = uniform(0, 1) * w, uniform(0, 1) * h
    gu = torch.arange(w, dtype=dtype)[None, :]
    gv = torch.arange(h, dtype=dtype)[None, :]
    inside_u = (gu - cu[:, None]).abs() < side_u[:, None] / 2
    inside_v = (gv - cv[:, None]).abs() < side_v[:, None] / 2
    block = (inside_v[:, :, None] & inside_u[:, None, :])[:, None] & chosen()
    fill = torch.rand(b, c, 1, 1, generator=generator).to(dtype)
    images = torch.where(block, fill, images)
    return images.clamp_(0, 1).contiguous(memory_format=torch.channels_last)


def separable_blur(images: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    """``images`` (B, C, H, W) blurred by the 1D kernel ``taps`` (odd length) along each axis, edges replicated:
    a sum of shifted copies, which on a CPU is many times faster than a one-channel convolution of the same taps
    (about 6 against 150 ms for 32 crops of 160 px on two cores)."""
    r = (len(taps) - 1) // 2
    out = images.contiguous()
    for dim, pad in ((3, (r, r, 0, 0)), (2, (0, 0, r, r))):
        padded = F.pad(out, pad, mode="replicate")
        size = out.shape[dim]
        out = padded.narrow(dim, 0, size) * float(taps[0])
        for i in range(1, len(taps)):
            out.add_(padded.narrow(dim, i, size), alpha=float(taps[i]))
    return out


def field_of_view_bands(images: torch.Tensor, generator: torch.Generator, probability: float) -> torch.Tensor:
    """Grey bands where a user's camera would see nothing: a lens narrower than the canonical one (a 16:9 camera
    seen through the Kinect's 6:5 frame) reaches the network as the canonical image with grey rows or columns
    (``robloc.infer``). Labels stay: the robot is where it is, seen or not. Per image, with ``probability``:
    rows or columns, keeping 45-100 % of the frame, placed anywhere."""
    if probability <= 0:
        return images
    b, _, h, w = images.shape
    u = torch.rand(b, 4, generator=generator)
    on = u[:, 0] < probability
    rows = u[:, 1] < 0.7  # wide cameras (16:9) are the common case: bands above and below
    keep = 0.45 + 0.55 * u[:, 2]
    start = (1 - keep) * u[:, 3]
    y = (torch.arange(h) + 0.5) / h
    x = (torch.arange(w) + 0.5) / w
    out_y = (y[None] < start[:, None]) | (y[None] > (start + keep)[:, None])  # (b, h)
    out_x = (x[None] < start[:, None]) | (x[None] > (start + keep)[:, None])  # (b, w)
    band = torch.where(rows[:, None, None], out_y[:, :, None].expand(b, h, w), out_x[:, None, :].expand(b, h, w))
    band &= on[:, None, None]
    grey = torch.tensor(PAD_GREY / 255.0, dtype=images.dtype)
    return torch.where(band[:, None], grey, images).contiguous(memory_format=torch.channels_last)


def photo_spectra(photos, count: int, size: tuple[int, int], seed: int) -> torch.Tensor:
    """The Fourier amplitudes (``count``, 3, H, W) of ``count`` random crops of real photos (a
    ``robloc.render.textures.PhotoLibrary``) at the training images' ``size`` (W, H): what ``fourier_style`` takes
    its photographic statistics from."""
    rng = np.random.default_rng([seed, 4_000_037])
    w, h = size
    crops = np.stack([photos.crop(rng, w, h) for _ in range(count)]).astype(np.float32) / 255.0
    return torch.fft.fft2(torch.from_numpy(crops).permute(0, 3, 1, 2)).abs()


def fourier_style(
    images: torch.Tensor, spectra: torch.Tensor | None, generator: torch.Generator, probability: float
) -> torch.Tensor:
    """Fourier-domain amplitude mixing (FDA, Yang and Soatto 2020) toward real photos, each image with
    ``probability``, vectorised: the lowest frequencies of the image's amplitude spectrum (a window of 0.6-3 % of
    each side around zero, where illumination, colour cast and tonal range live) are mixed 30-100 % toward those
    of a random photo's (``spectra``, ``photo_spectra``); the phase, and with it every edge and shape, stays. So
    a render takes on a photo's lighting and colour statistics without its content, and labels stay."""
    if probability <= 0 or spectra is None:
        return images
    b, _, h, w = images.shape
    on = torch.rand(b, generator=generator) < probability
    pick = torch.randint(len(spectra), (b,), generator=generator)
    beta = 0.006 + 0.024 * torch.rand(b, generator=generator)
    mix = 0.3 + 0.7 * torch.rand(b, generator=generator)
    chosen = torch.nonzero(on).flatten()
    if not len(chosen):
        return images
    x = images[chosen].float()
    f = torch.fft.fft2(x)
    amplitude, phase = f.abs(), f.angle()
    # the low-frequency window: frequencies within beta of each side from zero (fft2's corners)
    fy = torch.fft.fftfreq(h).abs()[None, :, None]
    fx = torch.fft.fftfreq(w).abs()[None, None, :]
    low = ((fy <= beta[chosen, None, None]) & (fx <= beta[chosen, None, None]))[:, None].float()
    target = spectra[pick[chosen]].to(amplitude.device)
    amplitude = amplitude + low * mix[chosen, None, None, None] * (target - amplitude)
    styled = torch.fft.ifft2(torch.polar(amplitude, phase)).real.clamp(0, 1)
    images = images.clone()
    images[chosen] = styled.to(images.dtype)
    return images.contiguous(memory_format=torch.channels_last)
