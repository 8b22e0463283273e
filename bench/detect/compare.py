"""The training benchmark's scikit-learn half: the same standardised features, the same
penalty and class weights, LogisticRegression(lbfgs), timed and scored on the same
split; printed beside squatwatch's figures and the targets."""

import json
import sys
import time

import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import accuracy_score, balanced_accuracy_score
from sklearn.preprocessing import StandardScaler


def load(d, name, n_features):
    x = np.fromfile(f"{d}/{name}.f32", dtype="<f4").reshape(-1, n_features)
    y = np.fromfile(f"{d}/{name}.u8", dtype=np.uint8)
    return x, y


def main():
    d = sys.argv[1]
    meta = json.load(open(f"{d}/meta.json"))
    n_features = meta["features"]
    xtr, ytr = load(d, "train", n_features)
    xte, yte = load(d, "test", n_features)
    scaler = StandardScaler().fit(xtr)
    xtr, xte = scaler.transform(xtr), scaler.transform(xte)
    clf = LogisticRegression(
        C=meta["sklearn_c"], class_weight="balanced", solver="lbfgs", max_iter=2000, tol=1e-5
    )
    t = time.perf_counter()
    clf.fit(xtr, ytr)
    fit_s = time.perf_counter() - t
    pred = clf.predict(xte)
    acc, bal = accuracy_score(yte, pred), balanced_accuracy_score(yte, pred)
    print(f"dataset: {meta['rows']} patches x {n_features} features (split {meta['train_rows']} / {meta['test_rows']}, grouped)")
    print(f"squatwatch train() with the penalty search: {meta['train_s']:.2f} s   (target <= 20 s)")
    print(f"one fit at lambda = {meta['lambda']:g} (sklearn C = {meta['sklearn_c']:.3g}):")
    print(f"  squatwatch   {meta['fit_s']:7.2f} s, {meta['fit_iterations']} iterations, accuracy {100 * meta['accuracy']:.2f} %, balanced {100 * meta['balanced_accuracy']:.2f} %")
    print(f"  scikit-learn {fit_s:7.2f} s, {int(np.max(clf.n_iter_))} iterations, accuracy {100 * acc:.2f} %, balanced {100 * bal:.2f} %")
    print(f"accuracy difference: {100 * abs(acc - meta['accuracy']):.2f} points   (target <= 1)")
    print(f"time ratio scikit-learn / squatwatch: {fit_s / meta['fit_s']:.1f}x   (goal >= 5x)")


if __name__ == "__main__":
    main()
