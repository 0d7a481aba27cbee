"""``serving.auth``: token files, and the holder of a bearer token found by comparing with every token."""

from __future__ import annotations

import hmac

import pytest
from pydantic import SecretStr

from serving import auth
from serving.auth import BearerTokens, TokenFileError, read_token_file


def test_a_token_file_maps_ids_to_tokens_and_skips_comments_and_blank_lines(tmp_path):
    f = tmp_path / "robots.txt"
    f.write_text("# the site's robots\n\nrobot1:tok-one\n  robot2 : tok:two  \n")
    tokens = read_token_file(f)
    assert {k: v.get_secret_value() for k, v in tokens.items()} == {"robot1": "tok-one", "robot2": "tok:two"}
    assert "tok-one" not in repr(tokens)


@pytest.mark.parametrize("text, what", [("robot1 tok-secret-1\n", "line 1: not 'id:token'"),
                                        ("robot1:\n", "line 1: not 'id:token'"),
                                        (":tok-secret-1\n", "line 1: not 'id:token'"),
                                        ("r1:tok-secret-1\nr2:tok secret-2\n", "line 2: not 'id:token'"),
                                        ("r1:tok-secret-1\nr1:tok-secret-2\n", "line 2: the id 'r1' appears twice"),
                                        ("# nothing\n", "no 'id:token' line")])
def test_a_bad_line_is_named_by_its_number_never_shown(tmp_path, text, what):
    f = tmp_path / "robots.txt"
    f.write_text(text)
    with pytest.raises(TokenFileError) as err:
        read_token_file(f)
    assert what in str(err.value) and "secret" not in str(err.value)


def test_an_unreadable_file_is_a_token_file_error(tmp_path):
    with pytest.raises(TokenFileError, match="cannot read it"):
        read_token_file(tmp_path / "missing.txt")


def test_the_holder_of_a_token_and_no_one_for_a_wrong_or_missing_one():
    tokens = BearerTokens({"robot1": SecretStr("aaaa"), "robot2": SecretStr("bbbbbbbb")})
    assert tokens.holder("bbbbbbbb") == "robot2" and tokens.holder(" aaaa ") == "robot1"
    assert tokens.holder("aaa") is None and tokens.holder("aaaab") is None and tokens.holder("") is None
    assert tokens.holder(None) is None
    assert repr(tokens) == "BearerTokens(2 holders)" and len(tokens) == 2
    with pytest.raises(ValueError, match="empty"):
        BearerTokens({"robot1": SecretStr("")})


def test_every_token_is_compared_whichever_matches(monkeypatch):
    """No early exit: the time taken does not say which holder matched, or whether one did."""
    calls: list[tuple[int, int]] = []
    compare = hmac.compare_digest

    def counting(a: bytes, b: bytes) -> bool:
        calls.append((len(a), len(b)))
        return compare(a, b)

    monkeypatch.setattr(auth.hmac, "compare_digest", counting)
    tokens = BearerTokens({f"robot{i}": SecretStr(f"token-{i}" * (i + 1)) for i in range(5)})
    for presented in ("token-0", "token-4" * 5, "nobody's", "x" * 500):
        calls.clear()
        tokens.holder(presented)
        assert calls == [(32, 32)] * 5  # SHA-256 digests: one length, whatever the tokens' lengths


def test_a_token_file_is_read_again_when_it_changes_and_a_bad_change_keeps_the_last_good_tokens(tmp_path, caplog):
    f = tmp_path / "robots.txt"
    f.write_text("robot1:tok-secret-1\n")
    now = [0.0]
    tokens = auth.TokenFile(f, check_every_s=1.0, clock=lambda: now[0])
    assert tokens.holder("tok-secret-1") == "robot1" and tokens.holder("tok-secret-2") is None
    f.write_text("robot1:tok-secret-1\nrobot2:tok-secret-2\n")  # rewritten in place, as make certs does
    assert tokens.holder("tok-secret-2") is None  # not looked at again within check_every_s
    now[0] = 1.5
    assert tokens.holder("tok-secret-2") == "robot2" and tokens.reloads == 1 and len(tokens) == 2
    f.write_text("robot1 tok-secret-1\n")  # broken: the last good tokens stay
    now[0] = 3.0
    with caplog.at_level("WARNING", logger="edgecloud.auth"):
        assert tokens.holder("tok-secret-2") == "robot2"
        now[0] = 4.5
        assert tokens.holder("tok-secret-1") == "robot1"  # unchanged since: no second warning
    assert tokens.failed_reloads == 1 and "line 1: not 'id:token'" in caplog.text and "secret" not in caplog.text
    f.unlink()
    now[0] = 6.0
    assert tokens.holder("tok-secret-1") == "robot1" and tokens.failed_reloads == 2
    (tmp_path / "rotated.txt").write_text("robot1:tok-secret-3\n")
    f.symlink_to(tmp_path / "rotated.txt")  # a Kubernetes secret's update: the path now points elsewhere
    now[0] = 7.5
    assert tokens.holder("tok-secret-3") == "robot1" and tokens.holder("tok-secret-1") is None
    assert "secret" not in repr(tokens)
    with pytest.raises(TokenFileError):
        auth.TokenFile(tmp_path / "missing.txt")
