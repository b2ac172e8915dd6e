# The label table: phonemes (CELEX DISC) to the 13 visemes of Paier et al. 2021, Table 1, and the
# 6 expression labels. Label ids follow the order below: visemes 0-12, then expressions 13-18.
# A studio may edit this file; the annotations stage's key covers it, so an edit reruns what it affects.
# (The paper prints the I row as "l i j"; its first symbol is read here as DISC `I`.)
visemes:
  P: [b, m, p]
  T: [d, n, s, t]
  "-": ["@", N, g, h, k, x]
  L: [l]
  F: [f, v]
  I: [I, i, j]
  E: [E, e]
  A: [a]
  O: ["&", O, Q, o]
  U: [U, Y, u, y]
  R: [r]
  S: [z]
  $: [S]
expressions: [openmouth, sad, smile, disgust, blowcheeks, idle]
# Other phoneme alphabets, mapped to DISC before the table above applies.
sampa:
  "@": "@"
  N: N
  S: S
  Z: Z
  I: I
  E: E
  O: O
  U: U
  Y: Y
  "a:": a
  "e:": e
  "i:": i
  "o:": o
  "u:": u
  "y:": y
  "E:": E
  "2:": "&"
  "9": "&"
  "6": r
  R: r
  C: x
  j: j
  ts: t
  pf: p
ipa:
  "ə": "@"
  "ŋ": N
  "ʃ": S
  "ʒ": z
  "ɪ": I
  "ɛ": E
  "ɔ": O
  "ʊ": U
  "ʏ": Y
  "aː": a
  "eː": e
  "iː": i
  "oː": o
  "uː": u
  "yː": y
  "ɛː": E
  "øː": "&"
  "œ": "&"
  "ɐ": r
  "ʁ": r
  "ç": x
  "χ": x
  "ts": t
  "pf": p
