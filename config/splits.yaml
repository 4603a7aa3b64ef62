# Demonstration splits (issue 14). Planner parameters are chosen on the tune split only; the
# test split is what the benchmarks report (README quotes it). A demonstration belongs to a
# split by its subject, the part of its file name before the first "_"
# (DexYCB: subject-01_20200709_141931.json). Demonstrations of no listed subject (the project's
# operator demos) are "unsplit" and count only in "all".
tune: [subject-01, subject-02, subject-03]
test: [subject-04, subject-05]
