"""A small Llama-like tokenizer for the fixtures (HF ``tokenizers``, BPE + Metaspace).

Layout of the 512-id vocabulary:

* 0 ``<unk>``, 1 ``<s>`` (BOS), 2 ``</s>`` (EOS);
* 3..255 text pieces learned on LIBERO-like instructions inside the OpenVLA prompt (padded with
  ``<reserved_k>`` tokens if the trainer learns fewer), including the standalone ``"▁"`` piece
  that plays the role of Llama's 29871;
* 256..511 the 256 OpenVLA action tokens, added as tokens ``<act_k>`` with id ``256 + k``.
"""

from __future__ import annotations

from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, processors, trainers

PROMPT_TEMPLATE = "In: What action should the robot take to {instruction}?\nOut:"
TEXT_VOCAB = 256
VOCAB_BASE = 512
UNK, BOS, EOS = 0, 1, 2
SPACE_PIECE = "\u2581"

# LIBERO-like instructions (spatial / object / goal / long flavours).
INSTRUCTIONS = [
    "pick up the alphabet soup and place it in the basket",
    "pick up the cream cheese and place it in the basket",
    "pick up the salad dressing and place it in the basket",
    "pick up the bbq sauce and place it in the basket",
    "pick up the ketchup and place it in the basket",
    "pick up the tomato sauce and place it in the basket",
    "pick up the butter and place it in the basket",
    "pick up the milk and place it in the basket",
    "pick up the chocolate pudding and place it in the basket",
    "pick up the orange juice and place it in the basket",
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "pick up the black bowl next to the ramekin and place it on the plate",
    "pick up the black bowl from table center and place it on the plate",
    "pick up the black bowl on the cookie box and place it on the plate",
    "pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate",
    "pick up the black bowl on the ramekin and place it on the plate",
    "pick up the black bowl next to the cookie box and place it on the plate",
    "pick up the black bowl on the stove and place it on the plate",
    "pick up the black bowl next to the plate and place it on the plate",
    "pick up the black bowl on the wooden cabinet and place it on the plate",
    "open the middle drawer of the cabinet",
    "put the bowl on the stove",
    "put the wine bottle on top of the cabinet",
    "open the top drawer and put the bowl inside",
    "put the bowl on top of the cabinet",
    "push the plate to the front of the stove",
    "put the cream cheese in the bowl",
    "turn on the stove",
    "put the bowl on the plate",
    "put the wine bottle on the rack",
    "put both the alphabet soup and the tomato sauce in the basket",
    "put both the cream cheese box and the butter in the basket",
    "turn on the stove and put the moka pot on it",
    "put the black bowl in the bottom drawer of the cabinet and close it",
    "put the white mug on the left plate and put the yellow and white mug on the right plate",
    "pick up the book and place it in the back compartment of the caddy",
    "put the white mug on the plate and put the chocolate pudding to the right of the plate",
    "put both the alphabet soup and the cream cheese box in the basket",
    "put both moka pots on the stove",
    "put the yellow and white mug in the microwave and close it",
]


def prompt_for(instruction: str) -> str:
    return PROMPT_TEMPLATE.format(instruction=instruction.lower())


def build_tokenizer() -> Tokenizer:
    """Train the tokenizer (deterministic: BPE on a fixed corpus)."""
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Metaspace(replacement=SPACE_PIECE, prepend_scheme="first", split=True),
            pre_tokenizers.Split(Regex(r"[^\w" + SPACE_PIECE + "]"), behavior="isolated"),
        ]
    )
    tok.decoder = decoders.Metaspace(replacement=SPACE_PIECE, prepend_scheme="first", split=True)
    corpus = [prompt_for(i) for i in INSTRUCTIONS] + [i for i in INSTRUCTIONS] + ["Out: " + SPACE_PIECE]
    trainer = trainers.BpeTrainer(
        vocab_size=TEXT_VOCAB,
        min_frequency=1,
        special_tokens=["<unk>", "<s>", "</s>"],
        initial_alphabet=[SPACE_PIECE],
        show_progress=False,
    )
    tok.train_from_iterator(corpus * 4, trainer=trainer)
    n = tok.get_vocab_size()
    if n > TEXT_VOCAB:
        raise RuntimeError(f"text vocabulary {n} exceeds {TEXT_VOCAB}")
    if n < TEXT_VOCAB:
        tok.add_tokens([f"<reserved_{k}>" for k in range(TEXT_VOCAB - n)])
    tok.add_special_tokens([f"<act_{k}>" for k in range(VOCAB_BASE - TEXT_VOCAB)])
    assert tok.get_vocab_size() == VOCAB_BASE, tok.get_vocab_size()
    assert tok.token_to_id("<act_0>") == TEXT_VOCAB
    assert tok.token_to_id(f"<act_{VOCAB_BASE - TEXT_VOCAB - 1}>") == VOCAB_BASE - 1
    assert (tok.token_to_id("<unk>"), tok.token_to_id("<s>"), tok.token_to_id("</s>")) == (UNK, BOS, EOS)
    tok.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[("<s>", BOS)])
    return tok


def append_token_id(tok: Tokenizer) -> int:
    tid = tok.token_to_id(SPACE_PIECE)
    if tid is None:
        raise RuntimeError("tokenizer has no standalone '\u2581' piece")
    return tid


def encode_prompt(tok: Tokenizer, instruction: str) -> list[int]:
    """OpenVLA ``predict_action`` rule: BOS + prompt, then append "▁" if it is not last."""
    ids = tok.encode(prompt_for(instruction)).ids
    app = append_token_id(tok)
    if ids[-1] != app:
        ids.append(app)
    return ids
