"""Write params.yaml from the ml.config defaults, carrying the source comments along.

Run from the repository root after changing a section in ml/config.py: `python tools/write_params.py`
(tests/ml/test_config.py checks the two agree)."""
import ast
import re

import yaml

from ml.config import Params

src = open("ml/config.py").read()
lines = src.splitlines()
tree = ast.parse(src)
comments = {}  # (class, field) -> comment text
docs = {}
for node in tree.body:
    if isinstance(node, ast.ClassDef):
        docs[node.name] = (ast.get_docstring(node) or "").splitlines()[0] if ast.get_docstring(node) else ""
        for item in node.body:
            if isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name):
                ln = item.lineno - 1
                text = []
                m = re.search(r"#\s*(.*)$", lines[item.end_lineno - 1])
                pre = []
                j = ln - 1
                while j >= 0 and lines[j].strip().startswith("#"):
                    pre.insert(0, lines[j].strip()[1:].strip())
                    j -= 1
                if m and '"' not in lines[item.end_lineno-1][m.start():]:
                    text.append(m.group(1))
                comments[(node.name, item.target.id)] = pre + text
p = Params()
sections = {name: type(getattr(p, name)).__name__ for name in Params.model_fields}
out = ["# objreg parameters: one section per flow/stage, validated by ml/config.py (unknown keys and",
       "# wrong types are errors naming the key). CPU-sized defaults; paper settings noted beside them.", ""]
for name, cls in sections.items():
    out.append(f"{name}:  # {docs.get(cls, '')}")
    for key, value in getattr(p, name).model_dump().items():
        dumped = yaml.safe_dump({key: value}, default_flow_style=True, width=1000).strip()
        dumped = dumped[1:-1] if dumped.startswith("{") else dumped
        c = comments.get((cls, key), [])
        if len(c) > 1 or (c and len(c[0]) > 60):
            for t in c:
                out.append(f"  # {t}")
            out.append(f"  {dumped}")
        elif c:
            out.append(f"  {dumped}  # {c[0]}")
        else:
            out.append(f"  {dumped}")
    out.append("")
open("params.yaml", "w").write("\n".join(out))
