"""The paper's published numbers (StereoMV2D, Tables I-VIII) as plain data.

These are the PAPER'S values, transcribed by hand from ``shared/paper/stereomv2d.tex``; nothing here was
measured by this project. ``tests/test_report.py`` parses the tex and checks every cell, so a typo fails.

Conventions: a "-" in the paper is ``None``; image sizes are written ``"1600x900"``; frames are strings
(SOLOFusion uses ``"16+1"``); FPS in Tables I is a string as printed (``"3.9/19.4"`` = full pipeline / 3D-only
from 2D proposals, RTX3090 fp32). Tables I-III give metrics as fractions (0.481), Tables IV-VIII as
percentages (39.5), as in the paper. Pre-training marks stay in the method name: ``†`` FCOS3D, ``‡`` DD3D,
``*`` nuImages. ``ours`` marks the paper's own method: the gray rows of Tables I-III and, in the ablations,
the full/default StereoMV2D configuration (39.5 mAP / 42.9 NDS).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Union

Cell = Union[str, float, None]


@dataclass(frozen=True)
class PaperRow:
    cells: tuple[Cell, ...]
    """One value per column of the table, the first being the row's label (method / strategy / ...)."""
    ours: bool = False

    @property
    def label(self) -> str:
        return str(self.cells[0])


@dataclass(frozen=True)
class PaperTable:
    number: int
    """The paper's table number (1 = Table I)."""
    label: str
    """The tex ``\\label``."""
    caption: str
    columns: tuple[str, ...]
    """Column headers as printed (arrows dropped)."""
    rows: tuple[PaperRow, ...]
    split: str = "nuScenes val"

    @property
    def roman(self) -> str:
        return ("I", "II", "III", "IV", "V", "VI", "VII", "VIII")[self.number - 1]

    @property
    def title(self) -> str:
        return f"Table {self.roman}"

    def records(self) -> list[dict[str, Any]]:
        return [{**dict(zip(self.columns, r.cells)), "ours": r.ours} for r in self.rows]


def _r(*cells: Cell, ours: bool = False) -> PaperRow:
    return PaperRow(tuple(cells), ours)


_NUS_COLS = ("Method", "Img Size", "Backbone", "Frames", "mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE")
_ABL = "mAP", "NDS"

TABLE_I = PaperTable(
    1,
    "tab:1",
    "3D object detection results on nuScenes val set. †: Pre-trained from FCOS3D. *: Pre-trained on nuImages. "
    "FPS is measured on RTX3090 with fp32. Our model is marked in gray . Bold indicates the best performance.",
    _NUS_COLS + ("FPS",),
    (
        _r("DETR3D", "1600x900", "ResNet-50", "1", 0.302, 0.373, 0.811, 0.282, 0.493, 0.979, 0.212, "6.2"),
        _r("PETR", "1408x512", "ResNet-50", "1", 0.339, 0.403, 0.748, 0.273, 0.539, 0.907, 0.203, "9.7"),
        _r("PETRv2", "1600x640", "ResNet-50", "2", 0.398, 0.494, 0.690, 0.273, 0.467, 0.424, 0.195, None),
        _r("MV2D-S*", "1408x512", "ResNet-50", "1", 0.398, 0.440, 0.665, 0.269, 0.507, 0.946, 0.203, "6.2/25.3"),
        _r("MV2D-T*", "1600x640", "ResNet-50", "2", 0.459, 0.546, 0.613, 0.265, 0.388, 0.385, 0.179, "3.1/14.9"),
        _r(
            "StereoMV2D-S*",
            "1408x512",
            "ResNet-50",
            "2",
            0.417,
            0.461,
            0.640,
            0.268,
            0.463,
            0.742,
            0.187,
            "3.9/19.4",
            ours=True,
        ),
        _r(
            "StereoMV2D-T*",
            "1600x640",
            "ResNet-50",
            "2",
            0.481,
            0.569,
            0.591,
            0.261,
            0.352,
            0.308,
            0.153,
            "2.2/11.3",
            ours=True,
        ),
        _r("DETR3D†", "1600x900", "ResNet-101", "1", 0.349, 0.434, 0.716, 0.268, 0.379, 0.842, 0.200, "3.7"),
        _r("BEVFormer†", "1600x900", "ResNet-101", "4", 0.416, 0.517, 0.673, 0.274, 0.372, 0.394, 0.198, "3.0"),
        _r("OA-BEVFormer†", "1600x900", "ResNet-101", "4", 0.431, 0.528, 0.664, 0.272, 0.388, 0.345, 0.205, None),
        _r("HV-BEV†", "1600x900", "ResNet-101", "4", 0.439, 0.533, 0.617, 0.264, 0.388, 0.375, 0.127, "2.2"),
        _r("PETRv2†", "1600x640", "ResNet-101", "2", 0.421, 0.524, 0.681, 0.267, 0.357, 0.377, 0.186, None),
        _r("BEVDet4D", "1600x640", "Swin-T", "2", 0.421, 0.545, 0.579, 0.258, 0.329, 0.301, 0.191, "1.9"),
        _r("GraphDETR4D†", "1408x512", "ResNet-101", "2", 0.462, 0.577, None, None, None, None, None, None),
        _r("Sparse4D†", "1600x900", "ResNet-101", "9", 0.444, 0.550, 0.603, 0.276, 0.360, 0.309, 0.178, "4.3"),
        _r("WidthFormer†", "1408x512", "ResNet-101", "2", 0.423, 0.531, 0.609, 0.269, 0.412, 0.302, 0.210, None),
        _r("Fast-BEV†", "1600x900", "ResNet-101", "4", 0.413, 0.535, 0.584, 0.279, 0.311, 0.329, 0.206, "11.6"),
        _r("SOLOFusion", "1408x512", "ResNet-101", "16+1", 0.483, 0.582, 0.503, 0.264, 0.381, 0.246, 0.207, None),
        _r("MV2D-S*", "1600x640", "ResNet-101", "1", 0.424, 0.470, 0.654, 0.267, 0.416, 0.888, 0.200, "4.5/17.7"),
        _r("MV2D-T*", "1600x640", "ResNet-101", "2", 0.471, 0.561, 0.593, 0.262, 0.340, 0.368, 0.184, "2.3/10.7"),
        _r(
            "StereoMV2D-S*",
            "1600x640",
            "ResNet-101",
            "2",
            0.442,
            0.497,
            0.621,
            0.264,
            0.368,
            0.524,
            0.195,
            "3.0/13.8",
            ours=True,
        ),
        _r(
            "StereoMV2D-T*",
            "1600x640",
            "ResNet-101",
            "2",
            0.499,
            0.592,
            0.535,
            0.258,
            0.317,
            0.239,
            0.171,
            "1.6/8.4",
            ours=True,
        ),
    ),
)

TABLE_II = PaperTable(
    2,
    "tab:2",
    "3D detection results on nuScenes test set. †: Pre-trained from FCOS3D. ‡: Pre-trained from DD3D. "
    "*: Pre-trained on nuImages. Our model is marked in gray . Bold indicates the best performance.",
    _NUS_COLS,
    (
        _r("BEVDet4D", "1600x640", "Swin-T", "2", 0.451, 0.569, 0.511, 0.241, 0.386, 0.301, 0.121),
        _r("GraphDETR3D†", "1600x640", "ResNet101", "1", 0.418, 0.472, 0.668, 0.250, 0.440, 0.876, 0.139),
        _r("PETRv2†", "1600x640", "ResNet101", "2", 0.456, 0.553, 0.601, 0.249, 0.391, 0.382, 0.123),
        _r("HV-BEV†", "1600x900", "ResNet101", "4", 0.464, 0.556, 0.604, 0.261, 0.380, 0.393, 0.132),
        _r("MV2D-T*", "1600x640", "ResNet101", "2", 0.483, 0.573, 0.567, 0.249, 0.359, 0.395, 0.116),
        _r("StereoMV2D-T*", "1600x640", "ResNet101", "2", 0.501, 0.588, 0.551, 0.244, 0.357, 0.366, 0.116, ours=True),
        _r("DETR3D‡", "1600x900", "VoVNetV2", "1", 0.412, 0.479, 0.641, 0.255, 0.394, 0.845, 0.133),
        _r("GraphDETR3D‡", "1600x640", "VoVNetV2", "1", 0.425, 0.495, 0.621, 0.251, 0.386, 0.790, 0.128),
        _r("PETRv2‡", "1600x640", "VoVNetV2", "2", 0.490, 0.582, 0.561, 0.243, 0.361, 0.343, 0.120),
        _r("Sparse4D†", "1600x900", "VoVNetV2", "9", 0.511, 0.595, 0.533, 0.263, 0.369, 0.317, 0.124),
        _r("VEDet‡", "1600x640", "VoVNetV2", "1", 0.505, 0.585, 0.545, 0.244, 0.346, 0.421, 0.123),
        _r("HV-BEV‡", "1600x900", "VoVNetV2", "4", 0.505, 0.598, 0.544, 0.249, 0.353, 0.318, 0.117),
        _r("OA-BEVFormer‡", "1600x900", "VoVNetV2", "4", 0.494, 0.575, 0.574, 0.256, 0.377, 0.385, 0.132),
        _r("BEVStereo‡", "1600x640", "VoVNetV2", "2", 0.525, 0.610, 0.431, 0.246, 0.358, 0.357, 0.138),
        _r("MV2D-T‡", "1600x640", "VoVNetV2", "2", 0.511, 0.596, 0.525, 0.243, 0.357, 0.357, 0.120),
        _r("StereoMV2D-T‡", "1600x640", "VoVNetV2", "2", 0.535, 0.622, 0.437, 0.241, 0.338, 0.323, 0.113, ours=True),
    ),
    split="nuScenes test",
)

TABLE_III = PaperTable(
    3,
    "tab:3",
    "3D detection results on Argoverse 2 val set. We evaluate 26 object categories with a range of 150 meters. "
    "Our model is marked in gray . Bold indicates the best performance.",
    ("Method", "Img Size", "Backbone", "Frames", "mAP", "CDS", "mATE", "mASE", "mAOE"),
    (
        _r("PETR", "960x640", "VoVNetV2", "1", 0.176, 0.122, 0.911, 0.339, 0.819),
        _r("PETRv2", "960x640", "VoVNetV2", "2", 0.188, 0.129, 0.801, 0.314, 0.778),
        _r("BEVStereo", "960x640", "VoVNetV2", "2", 0.146, 0.104, 0.847, 0.397, 0.901),
        _r("SOLOFusion", "960x640", "VoVNetV2", "16+1", 0.149, 0.106, 0.934, 0.425, 0.779),
        _r("MV2D-T", "960x640", "VoVNetV2", "2", 0.189, 0.132, 0.830, 0.346, 0.740),
        _r("StereoMV2D-T", "960x640", "VoVNetV2", "2", 0.194, 0.138, 0.811, 0.325, 0.723, ours=True),
    ),
    split="AV2 val",
)

TABLE_IV = PaperTable(
    4,
    "tab:4",
    "Comparison of different query generation strategies.",
    ("Strategy", "Query Num") + _ABL,
    (
        _r("fixed", "300", 36.1, 39.4),
        _r("fixed", "900", 36.2, 39.9),
        _r("fixed", "1500", 36.6, 40.6),
        _r("mono", "dynamic", 38.0, 41.2),
        _r("stereo", "dynamic", 38.4, 41.7),
        _r("mixed", "dynamic", 39.5, 42.9, ours=True),
    ),
)

TABLE_V = PaperTable(
    5,
    "tab:5",
    "Comparison of three fusion methods.",
    ("Fusion Methods",) + _ABL,
    (
        _r("avg-fusion", 38.2, 41.1),
        _r("attn-fusion", 39.1, 42.0),
        _r("statistic-gating", 39.5, 42.9, ours=True),
    ),
)

TABLE_VI = PaperTable(
    6,
    "tab:6",
    "Comparison of three RoI matching schemes.",
    ("Matching Methods",) + _ABL,
    (
        _r("appearance-only", 38.4, 41.5),
        _r("2D motion modeling", 38.7, 41.9),
        _r("3D motion modeling", 39.5, 42.9, ours=True),
    ),
)

TABLE_VII = PaperTable(
    7,
    "tab:7",
    "Comparison of different depth-matching execution regions.",
    ("Execution Region",) + _ABL + ("Memory",),
    (
        _r("RoI center", 38.8, 42.0, "~12000M"),
        _r("entire RoI", 39.5, 42.9, "~15500M", ours=True),
    ),
)

TABLE_VIII = PaperTable(
    8,
    "tab:8",
    "Comparison of different 2D detectors.",
    ("Resolution", "backbone", "detector") + _ABL + ("FPS",),
    (
        _r("704x256", "ResNet-50", "YOLOX", 37.6, 40.7, 27.6),
        _r("1600x640", "ResNet-50", "YOLOX", 39.2, 42.8, 8.2),
        _r("1600x640", "ResNet-50", "Faster-RCNN", 39.5, 42.9, 3.9, ours=True),
    ),
)

TABLES: dict[int, PaperTable] = {
    t.number: t for t in (TABLE_I, TABLE_II, TABLE_III, TABLE_IV, TABLE_V, TABLE_VI, TABLE_VII, TABLE_VIII)
}
