"""PNG figures of an offline analysis (matplotlib's Agg canvas; pyplot is not used).

Units on the axes: displacement in um, voltage in V, time in s or ms, frequency in Hz,
magnitude in dB, phase in degrees. Each function writes one file and returns its path.
"""

import math

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
import numpy as np

from ..core.hysteresis import branch_masks

UM = 1e6   # micrometres per metre
ASC = '#1f77b4'
DESC = '#d62728'


def _save(fig, path):
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return str(path)


def _input_axis(unit, input_signal):
    """(scale, label) of the input axis: a displacement reference in um, else volts."""
    if input_signal == 'reference' and unit == 'm':
        return UM, 'reference (um)'
    names = {'reference': 'reference voltage (V)', 'drive': 'drive voltage (V)',
             'piezo_voltage': 'piezo voltage (V)'}
    return 1.0, names.get(input_signal, 'input (V)')


def plot_loops(path, loops, unit, input_signal, output_signal, total_cycles):
    """Output against input per cycle; ascending and descending branches by colour.

    Branches are those of the hysteresis figure: split by the direction of the input.
    A loop of a few percent is a thin line at full scale, so the lower panel shows the
    output minus the straight line fitted through all drawn loops.
    """
    fig = Figure(figsize=(7, 7.5))
    ax, dev = fig.subplots(2, 1, sharex=True, height_ratios=(3, 2))
    sx, xlabel = _input_axis(unit, input_signal)
    drawn = [xy for xy in loops.values() if xy.size]
    fit = None
    if drawn:
        allxy = np.concatenate(drawn)
        if np.ptp(allxy[:, 0]) > 0.0:
            fit = np.polyfit(allxy[:, 0], allxy[:, 1], 1)
    labelled = False
    for xy in loops.values():
        if xy.size == 0:
            continue
        x, y = xy[:, 0], xy[:, 1]
        asc, desc = branch_masks(x)
        for mask, colour, name in ((asc, ASC, 'ascending'), (desc, DESC, 'descending')):
            label = None if labelled else name
            ax.plot(x * sx, np.where(mask, y, np.nan) * UM, color=colour, lw=1.0,
                    alpha=0.8, label=label)
            if fit is not None:
                dev.plot(x * sx, np.where(mask, y - np.polyval(fit, x), np.nan) * UM,
                         color=colour, lw=1.0, alpha=0.8, label=label)
        labelled = True
    dev.set_xlabel(xlabel)
    ax.set_ylabel(f'{output_signal} displacement (um)')
    dev.set_ylabel('minus straight-line fit (um)')
    shown = len(loops)
    more = f' (first {shown} of {total_cycles})' if total_cycles > shown else ''
    ax.set_title(f'Hysteresis loops per cycle{more}')
    for a in (ax, dev):
        a.grid(True, alpha=0.3)
    if labelled:
        ax.legend(loc='upper left')
    return _save(fig, path)


def plot_time(path, rows, unit, input_signal, output_signal):
    """Plot reference and measurement against time, the input and the tracking error.

    The input gets its own panel unless it is the displacement reference itself.
    """
    t, x, y, r = (rows[:, i] for i in range(4))
    has_ref = bool(np.isfinite(r).any())
    show_input = not (input_signal == 'reference' and unit == 'm')
    panels = 1 + show_input + has_ref
    fig = Figure(figsize=(8, 2.4 * panels + 1.0))
    axes = np.atleast_1d(fig.subplots(panels, 1, sharex=True))
    ax = axes[0]
    if has_ref:
        ax.plot(t, r * UM, color='0.4', lw=2.0, alpha=0.6, label='reference')
    ax.plot(t, y * UM, color=ASC, lw=1.0, label=f'measurement ({output_signal})')
    ax.set_ylabel('displacement (um)')
    ax.legend(loc='upper right')
    i = 1
    if show_input:
        sx, xlabel = _input_axis(unit, input_signal)
        axes[i].plot(t, x * sx, color='tab:green', lw=1.0)
        axes[i].set_ylabel(xlabel)
        i += 1
    if has_ref:
        axes[i].plot(t, (y - r) * UM, color=DESC, lw=1.0)
        axes[i].set_ylabel('error y - ref (um)')
    for a in axes:
        a.grid(True, alpha=0.3)
    axes[-1].set_xlabel('time (s)')
    fig.suptitle('Reference, measurement and tracking error')
    return _save(fig, path)


def plot_step(path, t, y, info, t_step, output_signal):
    """Step response with the 10/90 % levels, the 1 % band, rise and settling marked."""
    fig = Figure(figsize=(8, 5))
    ax = fig.add_subplot()
    ax.plot((t - t_step) * 1e3, y * UM, color=ASC, lw=1.0, label=f'{output_signal}')
    ax.axvline(0.0, color='0.5', lw=0.8, ls=':')
    if info is not None:
        y0, yf = info['y0'], info['yf']
        step = yf - y0
        for level, name in ((0.1, '10 %'), (0.9, '90 %')):
            ax.axhline((y0 + level * step) * UM, color='0.6', lw=0.8, ls='--')
            ax.annotate(name, (ax.get_xlim()[0], (y0 + level * step) * UM), fontsize=7)
        band = 0.01 * abs(step)
        ax.axhspan((yf - band) * UM, (yf + band) * UM, color='tab:green', alpha=0.15,
                   label='1 % band')
        ts = info['settling_time_s']
        if ts is not None and math.isfinite(ts):
            ax.axvline(ts * 1e3, color='tab:green', lw=1.0,
                       label=f'settling {ts * 1e3:.2f} ms')
        tr = info['rise_time_s']
        t10, t90 = (_first_crossing(t - t_step, (y - y0) / step, lv) for lv in (0.1, 0.9))
        if math.isfinite(t10) and math.isfinite(t90):
            ax.axvspan(t10 * 1e3, t90 * 1e3, color='tab:orange', alpha=0.2,
                       label=f'rise {tr * 1e3:.2f} ms')
        txt = (f"rise {tr * 1e3:.2f} ms, overshoot {info['overshoot_percent']:.1f} %, "
               f"undershoot {info['undershoot_percent']:.1f} %")
        ax.set_title(f'Step response: {txt}')
    else:
        ax.set_title('Step response (no step found)')
    ax.set_xlabel('time from the step (ms)')
    ax.set_ylabel('displacement (um)')
    ax.grid(True, alpha=0.3)
    ax.legend(loc='lower right')
    return _save(fig, path)


def _first_crossing(t, z, level):
    """Time z first reaches ``level`` after t = 0, linearly interpolated (as step_info)."""
    after = t >= 0.0
    t, z = t[after], z[after]
    hit = np.flatnonzero(z >= level)
    if hit.size == 0:
        return math.nan
    i = int(hit[0])
    if i == 0:
        return float(t[0])
    return float(t[i - 1] + (level - z[i - 1]) / (z[i] - z[i - 1]) * (t[i] - t[i - 1]))


def plot_bode(path, f, h, coherence, phase, unit, marks, used=None):
    """Bode magnitude and phase with the coherence below; ``marks`` {label: Hz} drawn.

    ``used`` (bool per bin): magnitude and phase only of the bins the figures used (in
    the chirp's band, coherent); the coherence of every bin.
    """
    ok = f > 0.0
    used = ok if used is None else (np.asarray(used, dtype=bool) & ok)
    fu, hu, pu = f[used], h[used], phase[used]
    f, coherence = f[ok], coherence[ok]
    fig = Figure(figsize=(8, 7.5))
    axes = fig.subplots(3, 1, sharex=True)
    with np.errstate(divide='ignore'):
        axes[0].semilogx(fu, 20.0 * np.log10(np.abs(hu)), color=ASC, lw=1.0)
    axes[0].set_ylabel('magnitude (dB, m/m)' if unit == 'm' else 'magnitude (dB, m/V)')
    axes[1].semilogx(fu, pu, color=ASC, lw=1.0)
    axes[1].set_ylabel('phase (degrees)')
    axes[2].semilogx(f, coherence, color='0.3', lw=1.0)
    axes[2].axhline(0.9, color=DESC, lw=0.8, ls='--', label='0.9 (bins used)')
    axes[2].set_ylabel('coherence')
    axes[2].set_ylim(0.0, 1.05)
    axes[2].legend(loc='lower left')
    axes[2].set_xlabel('frequency (Hz)')
    colours = ('tab:green', 'tab:orange', 'tab:purple')
    for (label, hz), colour in zip(marks.items(), colours):
        if hz is None or not math.isfinite(hz):
            continue
        for i, ax in enumerate(axes):
            ax.axvline(hz, color=colour, lw=0.9, ls=':',
                       label=f'{label}: {hz:.1f} Hz' if i == 0 else None)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(loc='lower left', fontsize=8)
    for ax in axes:
        ax.grid(True, which='both', alpha=0.3)
    fig.suptitle('Frequency response, input to output (H1 estimate)')
    return _save(fig, path)
