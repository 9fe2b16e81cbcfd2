"""The paper's Fig. 3: where the action tokens' input embeddings lie relative to the motion vocabulary's.

Why: the paper argues that action tokens live far from language (new rows, trained only by robot data) while motion
words are ordinary language the backbone already knows, and that motion pretraining pulls them together. A plot shows
it; a number compares runs without looking: ``gap`` = distance between the action-token centroid and the
motion-vocabulary centroid, in units of the vocabulary's spread (its RMS distance to its own centroid), computed in
the full embedding space (``gap_2d`` is the same in the plotted PCA plane).

Everything is pure numpy over rows read through the model's public ``embed``; plotting is separate.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from motionvla_jax.policy.grammar import motion_texts

CHI2_2D_95 = 5.991464547107979  # chi-square quantile, 2 degrees of freedom, p = 0.95
GROUPS = ("ordinary", "motion", "action")


@dataclasses.dataclass(frozen=True)
class EmbeddingAnalysis:
    ids: dict[str, np.ndarray]  # group -> token ids
    labels: dict[int, str]  # motion-vocabulary id -> its text
    points: dict[str, np.ndarray]  # group -> [n, 2] PCA coordinates
    ellipses: dict[str, tuple[np.ndarray, float, float, float]]  # group -> (centre, width, height, angle in degrees)
    explained: np.ndarray  # [2] variance fraction of the two components
    gap: float  # ||mu_action - mu_motion|| / spread_motion, full space
    gap_2d: float  # the same in the PCA plane
    gap_ordinary: float  # ||mu_action - mu_ordinary|| / spread_ordinary, full space

    def summary(self) -> dict:
        return {"gap": self.gap, "gap_2d": self.gap_2d, "gap_ordinary": self.gap_ordinary,
                "explained_variance": self.explained.tolist(),
                "counts": {g: int(len(self.ids[g])) for g in GROUPS}}


def motion_vocabulary(tokenizer) -> tuple[np.ndarray, dict[int, str]]:
    """Sorted ids of every token that appears in the 729 motion phrases, and each one's text."""
    ids = sorted({i for text in motion_texts() for i in tokenizer.encode(text, add_special_tokens=False)})
    return np.asarray(ids, np.int32), {int(i): tokenizer.decode([int(i)]) for i in ids}


def token_groups(tokenizer, *, action_begin: int, num_actions: int, text_ids: int, num_ordinary: int = 1000,
                 seed: int = 0) -> tuple[dict[str, np.ndarray], dict[int, str]]:
    """Token ids of the three groups: ordinary (a seeded sample of the ``text_ids`` plain ids, motion words
    excluded), motion vocabulary, action tokens."""
    motion, labels = motion_vocabulary(tokenizer)
    pool = np.setdiff1d(np.arange(text_ids), motion)
    rng = np.random.default_rng(seed)
    ordinary = np.sort(rng.choice(pool, size=min(num_ordinary, pool.size), replace=False)).astype(np.int32)
    actions = np.arange(action_begin, action_begin + num_actions, dtype=np.int32)
    return {"ordinary": ordinary, "motion": motion, "action": actions}, labels


def confidence_ellipse(points: np.ndarray, chi2: float = CHI2_2D_95) -> tuple[np.ndarray, float, float, float]:
    """(centre, width, height, angle°) of the Gaussian 95% region of 2-D points: the axes are
    ``2 sqrt(chi2 * eigenvalue)`` of the sample covariance along its eigenvectors."""
    points = np.asarray(points, np.float64)
    centre = points.mean(axis=0)
    cov = np.cov(points, rowvar=False) if len(points) > 1 else np.zeros((2, 2))
    values, vectors = np.linalg.eigh(cov)
    values = np.clip(values, 0.0, None)
    major = vectors[:, 1]
    angle = float(np.degrees(np.arctan2(major[1], major[0])))
    return centre, float(2 * np.sqrt(chi2 * values[1])), float(2 * np.sqrt(chi2 * values[0])), angle


def inside_ellipse(points: np.ndarray, ellipse) -> np.ndarray:
    """bool [n]: which points lie inside ``ellipse`` (as ``confidence_ellipse`` returns it)."""
    centre, width, height, angle = ellipse
    theta = np.radians(angle)
    rot = np.array([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])
    local = (np.asarray(points) - centre) @ rot.T
    return (local[:, 0] / (width / 2)) ** 2 + (local[:, 1] / (height / 2)) ** 2 <= 1.0


def centroid_gap(a: np.ndarray, b: np.ndarray) -> float:
    """||mean(a) - mean(b)|| / spread(b), spread = RMS distance of b's rows to their centroid."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    spread = np.sqrt(np.mean(np.sum((b - b.mean(axis=0)) ** 2, axis=1)))
    return float(np.linalg.norm(a.mean(axis=0) - b.mean(axis=0)) / max(spread, 1e-12))


def pca_2d(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean [D], components [2, D], explained variance fraction [2]) of ``rows``, by SVD of the centred rows."""
    rows = np.asarray(rows, np.float64)
    mean = rows.mean(axis=0)
    _, s, vt = np.linalg.svd(rows - mean, full_matrices=False)
    variance = s**2
    return mean, vt[:2], variance[:2] / variance.sum()


def analyze_rows(embeddings: dict[str, np.ndarray], ids: dict[str, np.ndarray],
                 labels: dict[int, str]) -> EmbeddingAnalysis:
    """The analysis of given embedding rows per group (pure; ``analyze_model`` reads them from a model)."""
    stacked = np.concatenate([embeddings[g] for g in GROUPS])
    mean, components, explained = pca_2d(stacked)
    points = {g: (np.asarray(embeddings[g], np.float64) - mean) @ components.T for g in GROUPS}
    return EmbeddingAnalysis(
        ids=ids, labels=labels, points=points, ellipses={g: confidence_ellipse(points[g]) for g in GROUPS},
        explained=explained, gap=centroid_gap(embeddings["action"], embeddings["motion"]),
        gap_2d=centroid_gap(points["action"], points["motion"]),
        gap_ordinary=centroid_gap(embeddings["action"], embeddings["ordinary"]))


def analyze_model(model, tokenizer, *, num_ordinary: int = 1000, seed: int = 0,
                  text_ids: int = 151643) -> EmbeddingAnalysis:
    """Input-embedding rows of a ``VLA`` (through ``model.llm.embed``) for the three groups, then ``analyze_rows``."""
    import jax.numpy as jnp

    cfg = model.config
    ids, labels = token_groups(tokenizer, action_begin=cfg.action_begin, num_actions=cfg.num_action_tokens,
                               text_ids=min(text_ids, cfg.action_begin), num_ordinary=num_ordinary, seed=seed)
    rows = {g: np.asarray(model.llm.embed(jnp.asarray(ids[g])[None])[0], np.float32) for g in GROUPS}
    return analyze_rows(rows, ids, labels)


COLORS = {"ordinary": "#9e9e9e", "motion": "#1f77b4", "action": "#d62728"}
NAMES = {"ordinary": "ordinary tokens", "motion": "motion vocabulary", "action": "action tokens"}


def plot(analyses: list[tuple[str, EmbeddingAnalysis]], out: str, *, max_labels: int = 40) -> str:
    """One panel per (title, analysis): PCA points, 95% ellipses, motion-word labels, the gap in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    fig, axes = plt.subplots(1, len(analyses), figsize=(6.2 * len(analyses), 5.6), squeeze=False)
    for ax, (title, result) in zip(axes[0], analyses):
        for group in GROUPS:
            pts = result.points[group]
            ax.scatter(pts[:, 0], pts[:, 1], s=6 if group == "ordinary" else 14, c=COLORS[group], alpha=0.55,
                       label=f"{NAMES[group]} ({len(pts)})", linewidths=0)
            centre, width, height, angle = result.ellipses[group]
            ax.add_patch(Ellipse(centre, width, height, angle=angle, fill=False, lw=1.6, ec=COLORS[group]))
            ax.plot(*centre, marker="x", c=COLORS[group], ms=8)
        for token, pt in list(zip(result.ids["motion"], result.points["motion"]))[:max_labels]:
            ax.annotate(result.labels[int(token)].strip() or repr(result.labels[int(token)]), pt, fontsize=6.5,
                        color=COLORS["motion"], alpha=0.9, xytext=(2, 2), textcoords="offset points")
        ax.set_title(f"{title}\ngap = {result.gap:.2f} (PCA plane {result.gap_2d:.2f}) vocabulary spreads")
        ax.set_xlabel(f"PC1 ({100 * result.explained[0]:.1f}% var)")
        ax.set_ylabel(f"PC2 ({100 * result.explained[1]:.1f}% var)")
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.25)
    fig.suptitle("Input embeddings: action tokens vs motion vocabulary (95% confidence ellipses)")
    fig.tight_layout()
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out
